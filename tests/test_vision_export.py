"""Vision graph export: MTCNN and face encoder ONNX files with the manifest's signatures, parity
gates on random and real inputs, and gated static int8 variants. The MTCNN checks read the session's
default bundle (its MTCNN graphs are this export, int8 included); the face encoder is exported here."""

from __future__ import annotations

import copy
import importlib.util

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")
if importlib.util.find_spec("facenet_pytorch") is None:
    pytest.skip("facenet-pytorch wheel not installed (MTCNN weights)", allow_module_level=True)

from facenet_reference import composed_scene  # noqa: E402

from ugotme.export.models.mtcnn_nets import load_mtcnn_nets  # noqa: E402
from ugotme.export.models.mtcnn_torch import TorchMTCNN  # noqa: E402
from ugotme.export.graphs.onnx_io import ExportError, require  # noqa: E402
from ugotme.export.graphs.vision import (OrtNet, _parity_gates, box_agreement_gate,  # noqa: E402
                                         export_mtcnn, graph_name)
from ugotme.runtime.bundle.manifest import (ROLE_ONET, ROLE_PNET, ROLE_RNET, graph_signature,  # noqa: E402
                                     sha256_file)
from ugotme.runtime.bundle.sessions import make_session  # noqa: E402

MTCNN_ROLES = (ROLE_PNET, ROLE_RNET, ROLE_ONET)


@pytest.fixture(scope="module")
def nets():
    return load_mtcnn_nets()


@pytest.fixture(scope="module")
def mtcnn_bundle(default_bundle):
    """The session's default bundle: its MTCNN graphs are ``export_mtcnn(folder, int8=True)`` of the
    real weights, which is what these tests check (the folder and the specs its manifest records)."""
    from ugotme.runtime.bundle.manifest import Manifest

    graphs = Manifest.load(default_bundle).graphs
    return default_bundle, {role: graphs[role] for role in MTCNN_ROLES}


def test_mtcnn_files_and_signatures(mtcnn_bundle):
    folder, specs = mtcnn_bundle
    assert set(specs) == set(MTCNN_ROLES)
    for role, spec in specs.items():
        sig = graph_signature(role)
        assert spec.inputs == list(sig.inputs) and spec.outputs == list(sig.outputs)
        assert spec.trained and "facenet-pytorch" in spec.weights_source
        f = spec.files["fp32"]
        assert f.file == graph_name(role, "fp32") == f"{role}.onnx"
        assert f.sha256 == sha256_file(folder / f.file)
        assert f.size_bytes == (folder / f.file).stat().st_size
        sess = make_session(folder / f.file)
        assert [i.name for i in sess.get_inputs()] == [t.name for t in sig.inputs]
        assert [o.name for o in sess.get_outputs()] == [t.name for t in sig.outputs]
        # Symbolic axes stay symbolic (strings), fixed ones are the declared ints.
        for got, want in zip(sess.get_inputs(), sig.inputs):
            assert [isinstance(d, str) for d in got.shape] == [isinstance(d, str) for d in want.shape]
            assert [d for d in got.shape if isinstance(d, int)] == [d for d in want.shape if isinstance(d, int)]


def test_mtcnn_fp32_gates_random_and_real(mtcnn_bundle):
    _, specs = mtcnn_bundle
    for role, spec in specs.items():
        gates = spec.files["fp32"].gates
        n_out = len(graph_signature(role).outputs)
        assert len(gates) == 2 * n_out
        assert sum(g.name.startswith("random") for g in gates) == n_out
        assert sum(g.name.startswith("real") and "astronaut" in g.inputs for g in gates) == n_out
        assert all(g.passed and g.value <= 1e-4 and g.threshold == 1e-4 for g in gates)


def test_mtcnn_int8_kept_or_rejected_consistently(mtcnn_bundle):
    folder, specs = mtcnn_bundle
    for role, spec in specs.items():
        path = folder / graph_name(role, "int8")
        if spec.int8_status == "kept":
            f = spec.files["int8"]
            assert path.is_file() and f.quantization == "static-qdq" and f.precision == "int8"
            assert f.sha256 == sha256_file(path)
            assert [g.metric for g in f.gates] == ["max_abs_diff", "latency_ratio", "box_iou_min", "box_iou_min"]
            assert all(g.passed for g in f.gates)
        else:
            assert spec.int8_status.startswith("rejected: ") and "threshold" in spec.int8_status
            assert "int8" not in spec.files and not path.exists()


def test_onnx_cascade_equals_torch_cascade_on_scene(mtcnn_bundle, nets):
    """The three fp32 graphs dropped into the torch cascade find the same faces (dynamic axes)."""
    folder, specs = mtcnn_bundle
    onnx_nets = tuple(OrtNet(folder / specs[r].files["fp32"].file) for r in MTCNN_ROLES)
    scene = composed_scene()
    want = TorchMTCNN(nets).detect(scene)
    got = TorchMTCNN(onnx_nets).detect(scene)
    assert len(got[0]) == len(want[0]) == 4
    np.testing.assert_allclose(got[0], want[0], atol=1e-2)
    np.testing.assert_allclose(got[1], want[1], atol=1e-5)
    np.testing.assert_allclose(got[2], want[2], atol=1e-2)


def test_parity_gate_catches_a_different_module(mtcnn_bundle, nets):
    folder, specs = mtcnn_bundle
    other = copy.deepcopy(nets[1])
    with torch.no_grad():
        other.dense5_2.bias.add_(0.01)
    x = torch.rand(3, 3, 24, 24) * 2 - 1
    gates = _parity_gates(folder / specs[ROLE_RNET].files["fp32"].file, other, "crops",
                          ["reg", "prob"], x, "random", "uniform")
    assert not gates[0].passed and gates[0].value == pytest.approx(0.01, rel=1e-2)
    assert gates[1].passed
    with pytest.raises(ExportError, match="reg onnx vs torch"):
        require(gates, "mtcnn_rnet fp32")


def test_export_needs_a_face(tmp_path, nets):
    with pytest.raises(ExportError, match="no R-/O-Net candidate crops"):
        export_mtcnn(tmp_path, real_image=np.full((96, 128, 3), 127, np.uint8), nets=nets)


def test_box_agreement_gate():
    boxes = np.array([[0, 0, 10, 10], [20, 20, 40, 40]], np.float32)
    g = box_agreement_gate("x", boxes[::-1] + 0.2, boxes, 0.9, "unit")
    assert g.passed and 0.9 < g.value < 1
    g = box_agreement_gate("x", boxes[:1], boxes, 0.9, "unit")
    assert not g.passed and g.value == 0.0
    assert box_agreement_gate("x", boxes[:0], boxes[:0], 0.9, "unit").passed


# --- face encoder -----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def face_inputs(nets):
    from ugotme.export.graphs.vision import real_face_inputs
    det = TorchMTCNN(nets)
    return {"real": real_face_inputs(count=3, seed=11, detector=det),
            "calib": real_face_inputs(count=4, seed=12, detector=det)}


@pytest.fixture(scope="module")
def face_bundle(tmp_path_factory, face_inputs):
    from ugotme.export.models.inception_resnet_v1 import InceptionResnetV1
    from ugotme.export.graphs.vision import export_face_encoder
    from ugotme.export.graphs import vision as vision_export

    torch.manual_seed(0)
    model = InceptionResnetV1().eval()
    folder = tmp_path_factory.mktemp("face_bundle")
    with pytest.MonkeyPatch.context() as mp:  # one recipe is enough to see the gate reject (each costs ~10 s)
        mp.setattr(vision_export, "FACE_INT8_RECIPES", vision_export.FACE_INT8_RECIPES[:1])
        spec = export_face_encoder(model, folder, int8=True, calib_faces=face_inputs["calib"],
                                   real_faces=face_inputs["real"], trained=False,
                                   weights_source="random init (test)")
    return folder, spec, model


def test_real_face_inputs_are_crops_and_deltas(face_inputs):
    x = face_inputs["real"]
    assert x.shape == (5, 3, 160, 160) and x.dtype == np.float32
    assert -1.0 <= x[:3].min() and x[:3].max() < 1.0  # crops: (x - 127.5) / 128
    np.testing.assert_array_equal(x[3], x[1] - x[0])  # deltas against the first crop
    assert np.abs(x[3]).max() > 0.1  # the jitter really moves the crop


@pytest.mark.slow
def test_face_encoder_export_gates_and_int8(face_bundle, face_inputs):
    from ugotme.runtime.bundle.manifest import ROLE_FACE
    folder, spec, model = face_bundle
    sig = graph_signature(ROLE_FACE)
    assert spec.inputs == list(sig.inputs) and spec.outputs == list(sig.outputs)
    assert not spec.trained and spec.weights_source == "random init (test)"
    f = spec.files["fp32"]
    assert f.file == "face_encoder.onnx" and f.sha256 == sha256_file(folder / f.file)
    assert [g.name.split(":")[0] for g in f.gates] == ["random", "real"]
    assert all(g.passed and g.value <= 1e-4 for g in f.gates)
    sess = make_session(folder / f.file)
    assert isinstance(sess.get_inputs()[0].shape[0], str)  # dynamic batch
    for n in (1, 4):  # batch sizes other than the export example
        x = face_inputs["calib"][:n]
        with torch.no_grad():
            want = model(torch.from_numpy(x)).numpy()
        got = sess.run(None, {"faces": x})[0]
        np.testing.assert_allclose(got, want, atol=1e-4)
    # int8: a randomly initialised encoder maps every face to nearly the same unit vector (cosine
    # > 0.999 between different faces), so int8 noise is as large as the signal: the relative
    # gate must reject it (the cosine gate alone would pass it) and the file must be gone.
    assert spec.int8_status.startswith("rejected: ")
    assert "deviation_over_spread" in spec.int8_status and "cosine_min" not in spec.int8_status
    assert "int8" not in spec.files and not (folder / "face_encoder.int8.onnx").exists()
    n = len(face_inputs["calib"])
    assert f"calibrated on {n} inputs of {n} given real face inputs" in spec.notes


def test_relative_deviation_gate():
    from ugotme.export.graphs.vision import relative_deviation_gate
    e = np.eye(4, 8)  # unit rows, pairwise distance sqrt(2)
    g = relative_deviation_gate("x", e + 0.01, e, 0.1, "unit")
    assert g.passed and g.value == pytest.approx(0.01 * np.sqrt(8) / np.sqrt(2))
    collapsed = np.ones((4, 8)) / np.sqrt(8) + np.eye(4, 8) * 1e-3  # nearly one vector for all
    g = relative_deviation_gate("x", collapsed + 1e-3, collapsed, 0.1, "unit")
    assert not g.passed and g.value > 1
    with pytest.raises(ExportError):
        relative_deviation_gate("x", e[:1], e[:1], 0.1, "unit")


def test_keep_or_reject_deletes_a_failing_int8_file(tmp_path):
    from ugotme.export.graphs.onnx_io import graph_file, max_abs_gate
    from ugotme.export.graphs.vision import _keep_or_reject
    from ugotme.runtime.bundle.manifest import GraphSpec
    (tmp_path / "g.onnx").write_bytes(b"fp32")
    spec = GraphSpec(inputs=[], outputs=[], files={"fp32": graph_file(tmp_path, "g.onnx", "fp32")},
                     trained=True, weights_source="test")
    (tmp_path / "g.int8.onnx").write_bytes(b"int8")
    _keep_or_reject(spec, tmp_path, "g.int8.onnx", [max_abs_gate("a", np.ones(2), np.zeros(2), 0.5, "unit")])
    assert spec.int8_status == "rejected: a max_abs_diff=1 (threshold 0.5)"
    assert not (tmp_path / "g.int8.onnx").exists() and set(spec.files) == {"fp32"}
    (tmp_path / "g.int8.onnx").write_bytes(b"int8")
    _keep_or_reject(spec, tmp_path, "g.int8.onnx", [max_abs_gate("a", np.ones(2), np.ones(2), 0.5, "unit")])
    assert spec.int8_status == "kept" and spec.files["int8"].quantization == "static-qdq"
