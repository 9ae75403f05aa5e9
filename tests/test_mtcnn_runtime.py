"""The torch-free MTCNN cascade (runtime/vision/mtcnn.py, runtime/vision/boxes.py).

Unit tests of the box arithmetic run without torch. Parity tests compare the numpy/ONNX cascade
with facenet-pytorch's real ``detect_face`` (tests/facenet_reference.py) and with our torch eager
cascade on the astronaut photo and on composed scenes; they need torch to export the real MTCNN
graphs once per module and skip without it.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from ugotme.runtime.vision import boxes as bx
from ugotme.runtime.vision.active_speaker import choose_active
from ugotme.runtime.bundle.loader import open_graphs
from ugotme.runtime.errors import ManifestError
from ugotme.runtime.bundle.manifest import DetectorConfig
from ugotme.runtime.vision.mtcnn import DetectorOptions, FaceDetector, pyramid_scales

sys.path.insert(0, str(Path(__file__).parent))
from vision_scenes import (MTCNN_ROLES, astronaut_rgb, canvas, mtcnn_dir, mtcnn_sessions,  # noqa: F401
                           speaker_scene)

# --- box arithmetic (no torch) ----------------------------------------------------------------


def _nms_bruteforce(boxes, scores, thr, mode):
    order = sorted(range(len(boxes)), key=lambda i: -scores[i])
    keep = []
    for i in order:
        ok = True
        for k in keep:
            one = 1.0 if mode == bx.NMS_MIN else 0.0
            iw = max(0.0, min(boxes[i][2], boxes[k][2]) - max(boxes[i][0], boxes[k][0]) + one)
            ih = max(0.0, min(boxes[i][3], boxes[k][3]) - max(boxes[i][1], boxes[k][1]) + one)
            ai = (boxes[i][2] - boxes[i][0] + one) * (boxes[i][3] - boxes[i][1] + one)
            ak = (boxes[k][2] - boxes[k][0] + one) * (boxes[k][3] - boxes[k][1] + one)
            inter = iw * ih
            o = inter / min(ai, ak) if mode == bx.NMS_MIN else inter / (ai + ak - inter)
            if o > thr:
                ok = False
                break
        if ok:
            keep.append(i)
    return keep


@pytest.mark.parametrize("mode", [bx.NMS_UNION, bx.NMS_MIN])
def test_nms_matches_bruteforce(mode):
    rng = np.random.default_rng(1)
    xy = rng.uniform(0, 200, (300, 2))
    wh = rng.uniform(5, 60, (300, 2))
    boxes = np.concatenate([xy, xy + wh], axis=1).astype(np.float32)
    scores = rng.uniform(0, 1, 300).astype(np.float32)
    for thr in (0.3, 0.5, 0.7):
        got = bx.nms(boxes, scores, thr, mode).tolist()
        assert got == _nms_bruteforce(boxes.tolist(), scores.tolist(), thr, mode)
        assert 0 < len(got) < 300


def test_nms_empty_and_identical():
    assert bx.nms(np.zeros((0, 4), np.float32), np.zeros(0, np.float32), 0.5).size == 0
    same = np.array([[0, 0, 10, 10]] * 3, np.float32)
    assert bx.nms(same, np.array([0.2, 0.9, 0.5]), 0.5).tolist() == [1]


def test_iou_matrix_by_hand():
    a = np.array([[0, 0, 10, 10]], float)
    b = np.array([[5, 0, 15, 10], [20, 20, 30, 30], [0, 0, 10, 10]], float)
    np.testing.assert_allclose(bx.iou_matrix(a, b), [[50 / 150, 0.0, 1.0]])


def test_candidates_regress_square_by_hand():
    prob = np.zeros((3, 4), np.float32)
    prob[1, 2] = 0.8  # row 1, column 2
    prob[2, 0] = 0.59  # below threshold
    reg = np.zeros((4, 3, 4), np.float32)
    reg[:, 1, 2] = [0.1, -0.1, 0.2, 0.0]
    c = bx.candidates_from_pnet(prob, reg, scale=0.5, threshold=0.6, stride=2, cell_size=12)
    # x: floor((2*2 + 1) / 0.5) = 10, floor((2*2 + 12) / 0.5) = 32; y: floor(3/0.5)=6, floor(14/0.5)=28
    np.testing.assert_allclose(c, [[10, 6, 32, 28, 0.8, 0.1, -0.1, 0.2, 0.0]], rtol=1e-6)
    r = bx.regress(c[:, :5], c[:, 5:9], plus_one=False)  # w = h = 22
    np.testing.assert_allclose(r[0, :4], [12.2, 3.8, 36.4, 28.0], rtol=1e-5)
    r1 = bx.regress(c[:, :5], c[:, 5:9], plus_one=True)  # w = h = 23
    np.testing.assert_allclose(r1[0, :4], [12.3, 3.7, 36.6, 28.0], rtol=1e-5)
    s = bx.square(np.array([[0, 0, 10, 4, 0.5]], np.float32))
    np.testing.assert_allclose(s, [[0, -3, 10, 7, 0.5]])


def test_crop_windows_clip_as_facenet():
    b = np.array([[-5.7, 3.2, 20.9, 700.0], [50, 50, 40, 60]], np.float32)
    win, valid = bx.crop_windows(b, width=100, height=80)
    # trunc(-5.7) = -5 -> raised to 1 -> start 0; y: trunc 3 -> start 2; x2 20, y2 clipped to 80
    assert win[0].tolist() == [2, 80, 0, 20] and valid.tolist() == [True, False]


def _adaptive_pool_reference(img, out_h, out_w):
    h, w, _ = img.shape
    out = np.zeros((out_h, out_w, 3))
    for i in range(out_h):
        y0, y1 = (i * h) // out_h, -((-(i + 1) * h) // out_h)
        for j in range(out_w):
            x0, x1 = (j * w) // out_w, -((-(j + 1) * w) // out_w)
            out[i, j] = img[y0:y1, x0:x1].reshape(-1, 3).mean(0)
    return out


def test_area_resize_matches_adaptive_pooling_by_hand():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    integral = bx.integral_image(img)
    np.testing.assert_allclose(bx.area_resize_image(integral, 22, 31), _adaptive_pool_reference(img, 22, 31),
                               atol=1e-4)
    windows = np.array([[3, 30, 5, 40], [0, 10, 0, 7], [20, 37, 40, 53]], np.int64)  # shrink and enlarge
    got = bx.area_resize_windows(integral, windows, 24, 24)
    for k, (r0, r1, c0, c1) in enumerate(windows):
        np.testing.assert_allclose(got[k], _adaptive_pool_reference(img[r0:r1, c0:c1], 24, 24), atol=1e-4)


def test_area_resize_matches_torch_interpolate_area():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(2)
    img = rng.integers(0, 256, (120, 170, 3), dtype=np.uint8)
    t = torch.from_numpy(img).permute(2, 0, 1)[None].float()
    want = torch.nn.functional.interpolate(t, size=(61, 97), mode="area")[0].permute(1, 2, 0).numpy()
    np.testing.assert_allclose(bx.area_resize_image(bx.integral_image(img), 61, 97), want, atol=1e-3)


def test_pyramid_scales_follow_config():
    cfg = DetectorConfig()
    scales = pyramid_scales(720, 1280, cfg)
    assert scales[0] == pytest.approx(cfg.pnet_cell_size / cfg.min_face_size)
    assert all(b / a == pytest.approx(cfg.scale_factor) for a, b in zip(scales, scales[1:]))
    assert 720 * scales[-1] >= cfg.pnet_cell_size > 720 * scales[-1] * cfg.scale_factor
    assert pyramid_scales(19, 500, cfg) == []  # shorter side below the minimum face size


def test_options_validation():
    with pytest.raises(ValueError):
        DetectorOptions(detect_max_side=5)
    with pytest.raises(ValueError):
        DetectorOptions(pyramid_resize="bilinear")


# --- the cascade on a stub bundle (no torch: onnx only) ----------------------------------------


def test_stub_bundle_runs_and_finds_nothing(tmp_path):
    pytest.importorskip("onnx")
    from stubs.make_stub_bundle import make_stub_bundle

    bundle = open_graphs(make_stub_bundle(tmp_path / "b"), MTCNN_ROLES)
    det = FaceDetector.from_bundle(bundle)
    faces = det.detect(np.ascontiguousarray(astronaut_rgb()[:, :, ::-1]))
    assert faces == [] and choose_active(faces, 512) is None
    with pytest.raises(ValueError):
        det.detect(np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError):
        det.detect(np.zeros((10, 10, 3), np.float32))
    with pytest.raises(ValueError):
        det.detect(np.zeros((10, 10, 3), np.uint8), channel_order="BRG")
    bundle.sessions.pop("mtcnn_onet")
    with pytest.raises(ManifestError):
        FaceDetector.from_bundle(bundle)


# --- parity with facenet-pytorch on real photos -----------------------------------------------


@pytest.fixture(scope="module")
def detector(mtcnn_dir):
    return FaceDetector(*mtcnn_sessions(mtcnn_dir), DetectorConfig())


class _CachedReference:
    """facenet-pytorch's results per scene name, computed once per module (torch is slow here)."""

    def __init__(self, scenes):
        from facenet_reference import FacenetReference

        self._ref = FacenetReference()
        self._scenes = scenes
        self._cache = {}

    def detect(self, name):
        if name not in self._cache:
            self._cache[name] = self._ref.detect(self._scenes[name])
        return self._cache[name]


@pytest.fixture(scope="module")
def facenet(scenes):
    return _CachedReference(scenes)


def _as_arrays(faces):
    return (np.array([f.box for f in faces], np.float64).reshape(-1, 4),
            np.array([f.score for f in faces], np.float64),
            np.array([f.landmarks for f in faces], np.float64).reshape(-1, 5, 2))


def _match(ours, ref_boxes):
    """For each reference box, the index of our box with the best IoU and that IoU."""
    iou = bx.iou_matrix(ref_boxes, ours)
    return iou.argmax(1), iou.max(1)


def _scenes():
    from facenet_reference import composed_scene

    return {"astronaut": astronaut_rgb(), "scene_1280x720": speaker_scene()[0],
            "scene_800x480": composed_scene(),
            "border": np.ascontiguousarray(astronaut_rgb()[80:, 200:])}  # face cut by the top-left corner


@pytest.fixture(scope="module")
def scenes():
    pytest.importorskip("torch")
    return _scenes()


@pytest.mark.parametrize("name", ["astronaut", "scene_1280x720", "scene_800x480", "border"])
def test_parity_with_facenet_detect_face(detector, facenet, scenes, name):
    rgb = scenes[name]
    ref_boxes, ref_probs, ref_points = facenet.detect(name)
    boxes, scores, points = _as_arrays(detector.detect(np.ascontiguousarray(rgb[:, :, ::-1]), "BGR"))
    assert len(ref_boxes) >= 1
    assert len(boxes) == len(ref_boxes), f"{name}: {len(boxes)} faces, facenet {len(ref_boxes)}"
    # same order (largest first), same numbers: the exact-area pyramid reproduces facenet
    np.testing.assert_allclose(boxes, ref_boxes, atol=0.05)
    np.testing.assert_allclose(points, ref_points, atol=0.05)
    np.testing.assert_allclose(scores, ref_probs, atol=1e-4)


def test_parity_with_torch_cascade(detector, scenes):
    pytest.importorskip("torch")
    from ugotme.export.models.mtcnn_torch import TorchMTCNN

    ref = TorchMTCNN()
    rgb = scenes["scene_800x480"]
    ref_boxes, ref_probs, ref_points = ref.detect(rgb)
    boxes, scores, points = _as_arrays(detector.detect(rgb, "RGB"))
    assert len(boxes) == len(ref_boxes) >= 3
    np.testing.assert_allclose(boxes, ref_boxes, atol=0.05)
    np.testing.assert_allclose(points, ref_points, atol=0.05)
    np.testing.assert_allclose(scores, ref_probs, atol=1e-4)


def test_bgr_rgb_and_views_give_the_same_faces(detector, scenes):
    rgb = scenes["astronaut"]
    a = detector.detect(rgb, "RGB")
    b = detector.detect(np.ascontiguousarray(rgb[:, :, ::-1]), "BGR")
    c = detector.detect(rgb[:, :, ::-1], "BGR")  # negative-stride view, not copied by the caller
    assert len(a) == 1 and a == b == c
    wrong = detector.detect(rgb, "BGR")  # channels swapped: the nets see a different image
    assert len(wrong) != 1 or wrong[0].box != a[0].box


def test_cv2_area_pyramid_within_a_few_pixels(mtcnn_dir, facenet, scenes):
    det = FaceDetector(*mtcnn_sessions(mtcnn_dir), DetectorConfig(), DetectorOptions(pyramid_resize="cv2_area"))
    for name in ("astronaut", "scene_1280x720"):
        ref_boxes, _, ref_points = facenet.detect(name)
        boxes, _, points = _as_arrays(det.detect(scenes[name], "RGB"))
        assert len(boxes) == len(ref_boxes)
        idx, iou = _match(boxes, ref_boxes)
        assert sorted(idx.tolist()) == list(range(len(boxes))) and iou.min() > 0.9
        assert np.abs(boxes[idx] - ref_boxes).max() < 6.0
        assert np.abs(points[idx] - ref_points).max() < 4.0


def test_downscaled_detection_maps_back_to_full_frame(mtcnn_dir, detector, scenes):
    rgb = scenes["scene_1280x720"]
    full = _as_arrays(detector.detect(rgb, "RGB"))
    small_det = FaceDetector(*mtcnn_sessions(mtcnn_dir), DetectorConfig(), DetectorOptions(detect_max_side=640))
    small = _as_arrays(small_det.detect(rgb, "RGB"))
    assert len(small[0]) == len(full[0]) == 3
    idx, iou = _match(small[0], full[0])
    assert sorted(idx.tolist()) == [0, 1, 2] and iou.min() > 0.85
    assert np.abs(small[0][idx] - full[0]).max() < 10.0  # full-frame pixels, not 640-wide ones
    assert np.abs(small[2][idx] - full[2]).max() < 10.0
    # the trade-off: a face under min_face_size / scale disappears at 640 but not at full size
    img = canvas()
    tiny = speaker_scene()[0][200:440, 530:750]
    import cv2

    tiny = cv2.resize(tiny, None, fx=0.15, fy=0.15, interpolation=cv2.INTER_AREA)  # face about 14 px
    img[300:300 + tiny.shape[0], 600:600 + tiny.shape[1]] = tiny
    assert len(detector.detect(img, "RGB")) >= 1
    assert small_det.detect(img, "RGB") == []


def test_no_face_images_give_nothing(detector):
    rng = np.random.default_rng(0)
    for img in (canvas(), np.full((480, 640, 3), 128, np.uint8), np.zeros((11, 11, 3), np.uint8),
                rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)):
        faces = detector.detect(img)
        assert faces == [] and choose_active(faces, img.shape[1]) is None


def test_face_on_the_border_is_found(detector, scenes):
    # clipped crops (the box extends past the frame) go through the cascade as facenet's do
    faces = detector.detect(scenes["border"], "RGB")
    assert len(faces) == 1 and faces[0].box[0] < 0 and faces[0].box[1] < 0


class _Yield(Exception):
    pass


def test_the_yield_point_is_asked_between_stages_and_can_stop_the_frame(mtcnn_dir, scenes):
    img = scenes["astronaut"]
    want = FaceDetector(*mtcnn_sessions(mtcnn_dir), DetectorConfig()).detect(img, "RGB")
    levels = len(pyramid_scales(*img.shape[:2], DetectorConfig()))

    class At:
        def __init__(self, stop_at: int = -1) -> None:
            self.calls: list[bool] = []
            self.stop_at = stop_at

        def pause_here(self, in_encode: bool) -> None:
            if len(self.calls) == self.stop_at:
                raise _Yield
            self.calls.append(in_encode)

        def hurried(self) -> bool:
            return False

    at = At()
    det = FaceDetector(*mtcnn_sessions(mtcnn_dir), DetectorConfig(), yield_point=at)
    assert det.detect(img, "RGB") == want  # the yield point changes nothing
    assert at.calls == [False] * (levels + 2)  # before each P-Net scale, before R-Net, before O-Net
    stopper = At(stop_at=levels)  # the call before R-Net
    det = FaceDetector(*mtcnn_sessions(mtcnn_dir), DetectorConfig(), yield_point=stopper)
    with pytest.raises(_Yield):
        det.detect(img, "RGB")
    stopper.stop_at = -1
    assert det.detect(img, "RGB") == want  # a stopped frame leaves nothing behind
