"""Face preprocessing (runtime/vision/face_preprocess.py) against hand computations."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from ugotme.runtime.errors import ManifestError
from ugotme.runtime.vision.face_preprocess import EmptyCropError, FacePreprocessor, NeutralNormaliser
from ugotme.runtime.bundle.manifest import FacePreprocess

CFG = FacePreprocess()
S = CFG.crop_size


def _frame(h=400, w=600, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _by_hand_rgb(crop_rgb_uint8):
    """(S, S, 3) uint8 RGB -> (3, S, S) float32 as the manifest says, written out by hand."""
    return ((crop_rgb_uint8.astype(np.float64) - 127.5) * 0.0078125).transpose(2, 0, 1)


def test_manifest_defaults_are_what_this_test_assumes():
    # the hand computations below spell the numbers out; they must be the manifest's
    assert (CFG.crop_size, CFG.pixel_offset, CFG.pixel_scale, CFG.channel_order, CFG.margin,
            CFG.interpolation) == (160, 127.5, 1 / 128, "RGB", 0, "area")


def test_same_size_box_is_the_pixels_scaled_and_reordered():
    bgr = _frame()
    pre = FacePreprocessor(CFG)
    box = (100.0, 50.0, 100.0 + S, 50.0 + S)
    out = pre.preprocess(bgr, box, "BGR")
    assert out.shape == (3, S, S) and out.dtype == np.float32
    want = _by_hand_rgb(bgr[50:50 + S, 100:100 + S, ::-1])
    np.testing.assert_allclose(out, want, atol=1e-6)
    assert out.min() >= -1.0 and out.max() < 1.0
    # an RGB frame gives the same face; its channels are not swapped again
    np.testing.assert_array_equal(pre.preprocess(np.ascontiguousarray(bgr[:, :, ::-1]), box, "RGB"), out)
    np.testing.assert_array_equal(pre.preprocess(bgr[:, :, ::-1], box, "RGB"), out)  # strided view


def test_double_size_box_is_2x2_means():
    bgr = _frame(seed=1)
    out = FacePreprocessor(CFG).preprocess(bgr, (10.4, 20.9, 10 + 2 * S, 20 + 2 * S), "BGR")  # int() truncates
    region = bgr[20:20 + 2 * S, 10:10 + 2 * S, ::-1].astype(np.float64)
    means = region.reshape(S, 2, S, 2, 3).mean(axis=(1, 3))
    want = _by_hand_rgb(np.floor(means + 0.5))  # INTER_AREA on uint8 rounds the mean
    assert np.abs(out - want).max() <= 0.0078125 + 1e-6  # at most one grey level (rounding of .5)
    assert np.mean(np.abs(out - want) < 1e-6) > 0.9


def test_box_clipped_to_frame_and_outside_frame():
    bgr = _frame(h=100, w=120)
    pre = FacePreprocessor(CFG)
    win = pre.window((-30.5, -10.0, 80.7, 150.0), 120, 100)
    assert (win.x0, win.y0, win.x1, win.y1) == (0, 0, 80, 100)
    assert pre.preprocess(bgr, (-30.5, -10.0, 80.7, 150.0)).shape == (3, S, S)
    for box in ((130, 10, 200, 60), (10, 100, 50, 140), (50, 50, 50, 80)):
        with pytest.raises(EmptyCropError):
            pre.preprocess(bgr, box)


def test_margin_as_facenet_extract_face():
    cfg = dataclasses.replace(CFG, margin=32)
    pre = FacePreprocessor(cfg)
    # box 128 wide: margin 32 * 128 / (160 - 32) = 32 source px in total, 16 per side
    win = pre.window((100, 100, 228, 228), 600, 400)
    assert (win.x0, win.y0, win.x1, win.y1) == (84, 84, 244, 244)
    bgr = _frame()
    np.testing.assert_allclose(pre.preprocess(bgr, (100, 100, 228, 228)), _by_hand_rgb(bgr[84:244, 84:244, ::-1]),
                               atol=1e-6)


def test_batch_writes_into_preallocated_array():
    frames = [_frame(seed=k) for k in range(3)]
    boxes = [(0, 0, S, S), (10, 10, 10 + S, 10 + S), (200, 100, 200 + S, 100 + S)]
    pre = FacePreprocessor(CFG)
    buf = np.full((5, 3, S, S), 7.0, np.float32)
    out = pre.preprocess_batch(frames, boxes, "BGR", out=buf)
    assert out.shape == (3, 3, S, S) and np.shares_memory(out, buf)
    for k in range(3):
        np.testing.assert_array_equal(out[k], pre.preprocess(frames[k], boxes[k], "BGR"))
    assert (buf[3:] == 7.0).all()  # rows past N untouched
    mixed = pre.preprocess_batch([frames[0], np.ascontiguousarray(frames[0][:, :, ::-1])], [boxes[0]] * 2,
                                 ["BGR", "RGB"])
    np.testing.assert_array_equal(mixed[0], mixed[1])
    with pytest.raises(ValueError):
        pre.preprocess_batch(frames, boxes, out=np.zeros((2, 3, S, S), np.float32))
    with pytest.raises(ValueError):
        pre.preprocess_batch(frames[:2], boxes)


def test_neutral_delta_first_face():
    pre = FacePreprocessor(CFG)
    faces = pre.preprocess_batch([_frame(seed=k) for k in range(4)], [(0, 0, S, S)] * 4)
    norm = NeutralNormaliser(CFG)
    norm.reset()
    assert norm.neutral is None
    first = norm.apply(faces[:2])
    np.testing.assert_array_equal(first[0], np.zeros((3, S, S), np.float32))
    np.testing.assert_allclose(first[1], faces[1] - faces[0], atol=1e-6)
    later = norm.apply(faces[2:])  # the neutral face stays the first of the utterance
    np.testing.assert_allclose(later, faces[2:] - faces[0], atol=1e-6)
    assert later.min() >= -2.0 and later.max() <= 2.0
    norm.reset()  # new utterance: a new first face
    np.testing.assert_array_equal(norm.apply(faces[3:])[0], np.zeros((3, S, S), np.float32))


def test_registered_neutral_face_and_in_place():
    pre = FacePreprocessor(CFG)
    faces = pre.preprocess_batch([_frame(seed=k) for k in range(3)], [(0, 0, S, S)] * 3)
    neutral = pre.preprocess(_frame(seed=9), (0, 0, S, S))
    norm = NeutralNormaliser(CFG)
    norm.reset(neutral)
    assert norm.registered
    want = faces - neutral
    got = norm.apply(faces.copy())
    np.testing.assert_allclose(got, want, atol=1e-6)
    inplace = faces.copy()
    assert norm.apply(inplace, out=inplace) is inplace
    np.testing.assert_allclose(inplace, want, atol=1e-6)
    with pytest.raises(ValueError):
        norm.reset(np.zeros((3, 10, 10), np.float32))


def test_no_normalisation_passes_through():
    norm = NeutralNormaliser(dataclasses.replace(CFG, neutral_normalisation="none"))
    norm.reset()
    faces = np.random.default_rng(0).uniform(-1, 1, (2, 3, S, S)).astype(np.float32)
    assert norm.apply(faces) is faces


def test_bad_config_is_a_manifest_error():
    with pytest.raises(ManifestError):
        FacePreprocessor(dataclasses.replace(CFG, interpolation="sinc"))
    with pytest.raises(ManifestError):
        FacePreprocessor(dataclasses.replace(CFG, channel_order="GBR"))
    with pytest.raises(ManifestError):
        NeutralNormaliser(dataclasses.replace(CFG, neutral_normalisation="mean"))


def test_real_face_from_detector_box():
    from skimage import data

    rgb = data.astronaut()
    box = (180.9, 62.0, 268.7, 172.8)  # the astronaut's MTCNN box (see test_mtcnn_runtime)
    face = FacePreprocessor(CFG).preprocess(rgb, box, "RGB")
    # facenet-pytorch's extract_face (numpy path): int() the box, slice, cv2 INTER_AREA to 160
    want = _by_hand_rgb(cv2.resize(rgb[62:172, 180:268], (S, S), interpolation=cv2.INTER_AREA))
    np.testing.assert_allclose(face, want, atol=1e-6)
    assert -1.0 <= face.min() < -0.5 and 0.5 < face.max() < 1.0  # a real face spans the range


def test_every_manifest_interpolation_has_a_filter():
    from ugotme.runtime.vision.face_preprocess import INTERPOLATIONS
    from ugotme.runtime.bundle.manifest import INTERPOLATION_NAMES

    assert tuple(INTERPOLATIONS) == INTERPOLATION_NAMES


def test_uint8_wrap_delta_by_hand():
    cfg = dataclasses.replace(CFG, neutral_normalisation="uint8_wrap_delta_first_face", pixel_scale=1 / 127.5)
    pre, norm = FacePreprocessor(cfg), NeutralNormaliser(cfg)
    a, b = _frame(S, S, 1), _frame(S, S, 2)
    faces = np.stack([pre.preprocess(x, (0, 0, S, S), "RGB") for x in (a, b)])
    got = norm.apply(faces)
    want = ((b.astype(np.int64) - a) % 256 - 127.5) / 127.5  # numpy uint8 b - a wraps the same way
    np.testing.assert_allclose(got[1], want.transpose(2, 0, 1), atol=1e-6)
    wrapped = (b - a).astype(np.float32).transpose(2, 0, 1)  # uint8 b - a wraps modulo 256
    np.testing.assert_array_equal(got[1], (wrapped - 127.5) * np.float32(1 / 127.5))
    assert np.all(got[0] == -1.0)
