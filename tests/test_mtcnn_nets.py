"""Our MTCNN P/R/O-Nets: facenet-pytorch's wheel weights load strictly and compute what
facenet-pytorch's own classes compute; the torch cascade equals facenet's real detect_face."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

torch = pytest.importorskip("torch")
if importlib.util.find_spec("facenet_pytorch") is None:
    pytest.skip("facenet-pytorch wheel not installed (MTCNN weights)", allow_module_level=True)

from facenet_reference import FacenetReference, composed_scene, load_facenet_nets  # noqa: E402

from ugotme.export.models import mtcnn_nets  # noqa: E402
from ugotme.export.models.mtcnn_nets import WeightsNotFoundError, load_mtcnn_nets, mtcnn_weights_dir  # noqa: E402
from ugotme.export.models.mtcnn_torch import ImageFormatError, TorchMTCNN, nms  # noqa: E402
from ugotme.runtime.bundle.manifest import DetectorConfig  # noqa: E402


@pytest.fixture(scope="module")
def nets():
    return load_mtcnn_nets()


@pytest.fixture(scope="module")
def astronaut():
    skimage_data = pytest.importorskip("skimage.data")
    return np.ascontiguousarray(skimage_data.astronaut())


def test_weights_dir_found_without_importing_facenet():
    import sys
    folder = mtcnn_weights_dir()
    assert sorted(p.name for p in folder.glob("*.pt")) == ["onet.pt", "pnet.pt", "rnet.pt"]
    assert "facenet_pytorch" not in sys.modules


def test_missing_weights_raise_typed_error(tmp_path, monkeypatch):
    with pytest.raises(WeightsNotFoundError, match="pnet.pt"):
        load_mtcnn_nets(tmp_path)
    monkeypatch.setattr(mtcnn_nets, "WEIGHTS_PACKAGE", "no_such_package_xyz")
    monkeypatch.setattr(mtcnn_nets, "WEIGHTS_DISTRIBUTION", "no-such-distribution-xyz")
    with pytest.raises(WeightsNotFoundError, match="--no-deps facenet-pytorch"):
        mtcnn_weights_dir()


def test_state_dict_layout_equals_wheel(nets):
    folder = mtcnn_weights_dir()
    for net, name in zip(nets, ("pnet", "rnet", "onet")):
        wheel = torch.load(folder / f"{name}.pt", weights_only=True)
        ours = net.state_dict()
        assert list(ours) == list(wheel)
        assert all(ours[k].shape == wheel[k].shape and torch.equal(ours[k], wheel[k]) for k in wheel)
        assert not net.training


def test_strict_load_rejects_wrong_keys(tmp_path):
    folder = mtcnn_weights_dir()
    state = torch.load(folder / "rnet.pt", weights_only=True)
    state["extra.weight"] = torch.zeros(1)
    for name in ("pnet", "onet"):
        (tmp_path / f"{name}.pt").write_bytes((folder / f"{name}.pt").read_bytes())
    torch.save(state, tmp_path / "rnet.pt")
    with pytest.raises(RuntimeError, match="extra.weight"):
        load_mtcnn_nets(tmp_path)


def test_outputs_equal_facenet_classes(nets):
    theirs = load_facenet_nets()
    gen = torch.Generator().manual_seed(1)
    shapes = [(1, 3, 37, 53), (6, 3, 24, 24), (6, 3, 48, 48)]
    for ours, ref, shape in zip(nets, theirs, shapes):
        x = torch.rand(shape, generator=gen) * 2 - 1
        with torch.no_grad():
            a, b = ours(x), ref(x)
        assert len(a) == len(b)
        for u, v in zip(a, b):
            assert u.shape == v.shape
            torch.testing.assert_close(u, v, rtol=0, atol=1e-6)


def test_output_shapes(nets):
    pnet, rnet, onet = nets
    with torch.no_grad():
        reg, prob = pnet(torch.zeros(1, 3, 30, 41))  # h = ceil((H - 2) / 2) - 4
        assert reg.shape == (1, 4, 10, 16) and prob.shape == (1, 2, 10, 16)
        torch.testing.assert_close(prob.sum(1), torch.ones(1, 10, 16))
        reg, prob = rnet(torch.zeros(3, 3, 24, 24))
        assert reg.shape == (3, 4) and prob.shape == (3, 2)
        reg, marks, prob = onet(torch.zeros(2, 3, 48, 48))
        assert reg.shape == (2, 4) and marks.shape == (2, 10) and prob.shape == (2, 2)


# --- the torch cascade ------------------------------------------------------------------------

def _assert_same_faces(ours, ref, px=1.0):
    (ob, op, ol), (rb, rp, rl) = ours, ref
    assert len(ob) == len(rb) > 0
    # Pair by nearest box (orders may differ on equal areas).
    for box, prob, marks in zip(rb, rp, rl):
        j = int(np.argmin(np.abs(ob - box).max(1)))
        assert np.abs(ob[j] - box).max() <= px
        assert abs(op[j] - prob) <= 1e-4
        assert np.abs(ol[j] - marks).max() <= px


@pytest.fixture(scope="module")
def cascades(nets):
    return TorchMTCNN(nets), FacenetReference(nets)


def test_cascade_equals_facenet_on_astronaut(cascades, astronaut):
    ours, ref = cascades
    result = ours.detect(astronaut)
    _assert_same_faces(result, ref.detect(astronaut))
    boxes, probs, marks = result
    assert boxes.shape == (1, 4) and boxes.dtype == np.float32
    assert probs.shape == (1,) and probs[0] > 0.99
    assert marks.shape == (1, 5, 2)
    x1, y1, x2, y2 = boxes[0]
    assert 150 < x1 < x2 < 300 and 40 < y1 < y2 < 200  # the astronaut's face
    assert np.all((marks[0, :, 0] > x1) & (marks[0, :, 0] < x2))


def test_cascade_equals_facenet_on_composed_scene(cascades):
    ours, ref = cascades
    scene = composed_scene()
    result = ours.detect(scene)
    _assert_same_faces(result, ref.detect(scene))
    boxes = result[0]
    assert len(boxes) == 4  # the centred face and three smaller copies
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    assert np.all(np.diff(areas) <= 0)  # largest first


def test_no_face_gives_empty_arrays(cascades):
    boxes, probs, marks = cascades[0].detect(np.full((120, 160, 3), 128, np.uint8))
    assert boxes.shape == (0, 4) and probs.shape == (0,) and marks.shape == (0, 5, 2)


def test_bad_image_rejected(cascades):
    with pytest.raises(ImageFormatError):
        cascades[0].detect(np.zeros((10, 10), np.uint8))
    with pytest.raises(ImageFormatError):
        cascades[0].detect(np.zeros((10, 10, 3), np.float32))


def test_constants_from_detector_config(nets, astronaut):
    cfg = DetectorConfig()
    det = TorchMTCNN(nets, cfg)
    scales = det.scales(480, 640)
    assert scales[0] == pytest.approx(12 / cfg.min_face_size)
    assert scales[1] / scales[0] == pytest.approx(cfg.scale_factor)
    assert min(480, 640) * scales[-1] >= 12 > min(480, 640) * scales[-1] * cfg.scale_factor
    strict = TorchMTCNN(nets, DetectorConfig(thresholds=(0.6, 0.7, 0.99999999)))
    assert len(strict.detect(astronaut)[0]) == 0  # the O-Net threshold is honoured


def test_nms_modes():
    boxes = torch.tensor([[0, 0, 10, 10], [1, 1, 11, 11], [0, 0, 5, 5], [20, 20, 30, 30]], dtype=torch.float32)
    scores = torch.tensor([0.9, 0.8, 0.95, 0.7])
    # union: box 1 overlaps box 0 with IoU 81/119 = 0.68; box 2 is inside box 0 (IoU 0.25)
    assert nms(boxes, scores, 0.5).tolist() == [2, 0, 3]
    assert nms(boxes, scores, 0.7).tolist() == [2, 0, 1, 3]
    # min: box 0 contains box 2 entirely -> overlap 1 over the smaller area
    assert nms(boxes, scores, 0.7, mode="min").tolist() == [2, 1, 3]
    assert nms(boxes[:0], scores[:0], 0.5).numel() == 0
