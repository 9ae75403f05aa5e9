"""The face inputs of reference-format bundles against a literal re-implementation of the paper's
training code (VisionLanguageEmotion ``datasets.py``: ``preprocess_input_vision_encoder``,
``Resize``, ``Transform`` at evaluation) on real face crops of the astronaut photo."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from ugotme.runtime.vision.face_preprocess import FacePreprocessor, NeutralNormaliser
from ugotme.runtime.bundle.manifest import FacePreprocess

torch = pytest.importorskip("torch")
Image = pytest.importorskip("PIL.Image")

from ugotme.export.models.reference_preprocess import reference_face_preprocess  # noqa: E402

BOX = (180.9, 62.0, 268.7, 172.8)  # the astronaut's MTCNN box (see test_mtcnn_runtime)
SIZE = 160


class PaperResize:
    """``datasets.Resize``, literally."""

    def __init__(self, target_size: int) -> None:
        self.target_size = target_size

    def __call__(self, img: np.ndarray) -> np.ndarray:
        interp = cv2.INTER_AREA if img.shape[0] > self.target_size else cv2.INTER_CUBIC
        return cv2.resize(img, dsize=(self.target_size, self.target_size), interpolation=interp)


def paper_transform(img) -> "torch.Tensor":
    """``transforms.ToTensor()`` then ``transforms.Normalize(mean=0.5, std=0.5)``, literally."""
    arr = np.array(img, copy=True)
    t = torch.from_numpy(arr).view(arr.shape[0], arr.shape[1], 3).permute(2, 0, 1).contiguous()
    t = t.to(torch.float32).div(255)
    mean = torch.as_tensor([0.5, 0.5, 0.5]).view(-1, 1, 1)
    std = torch.as_tensor([0.5, 0.5, 0.5]).view(-1, 1, 1)
    return t.sub_(mean).div_(std)


def paper_inputs(paths: list[str], neutral_norm: bool, neutral_face_path: str | None = None) -> np.ndarray:
    """``preprocess_input_vision_encoder(..., split_type='test')`` without the padding, literally."""
    resize = PaperResize(160)
    im_list = []
    if neutral_norm:
        ref_frame = cv2.imread(neutral_face_path) if neutral_face_path is not None else cv2.imread(paths[0])
        for img_path in paths:
            im = cv2.imread(img_path)
            if ref_frame.shape != im.shape:
                ref_frame = resize(ref_frame)
            im = im - ref_frame
            im_list.append(paper_transform(Image.fromarray(resize(im), mode="RGB")))
    else:
        for img_path in paths:
            im = cv2.imread(img_path)
            im_list.append(paper_transform(Image.fromarray(resize(im), mode="RGB")))
    return torch.stack(im_list, dim=0).numpy()


def _window(box, w: int, h: int) -> tuple[int, int, int, int]:
    x1, y1, x2, y2 = box
    return int(max(x1, 0)), int(max(y1, 0)), int(min(x2, w)), int(min(y2, h))


@pytest.fixture(scope="module")
def frames() -> list[tuple[np.ndarray, tuple[float, ...]]]:
    """Real frames (BGR) with a face box each: the photo at two scales (faces below and above 160 px,
    so both resize branches run), the box jittered as an utterance's frames would be."""
    from skimage import data

    rgb = data.astronaut()
    out = []
    rng = np.random.default_rng(3)
    for scale in (1.0, 2.0, 1.0, 2.0, 1.0):
        image = cv2.resize(rgb, None, fx=scale, fy=scale, interpolation=cv2.INTER_LINEAR) if scale != 1 else rgb
        dx, dy = rng.uniform(-6, 6, 2)
        box = tuple(v * scale + d for v, d in zip(BOX, (dx, dy, dx, dy)))
        out.append((np.ascontiguousarray(image[:, :, ::-1]), box))
    return out


def _crop_files(frames, folder: Path, size: int | None) -> list[str]:
    """Each frame's face window as an image file: resized to ``size`` with the paper's rule (its
    160-px face sequences) or, ``size=None``, at its own size (a neutral face file)."""
    paths = []
    for i, (bgr, box) in enumerate(frames):
        x0, y0, x1, y1 = _window(box, bgr.shape[1], bgr.shape[0])
        crop = bgr[y0:y1, x0:x1]
        crop = PaperResize(size)(crop) if size else crop
        path = folder / f"face_{i:03d}.png"  # lossless: cv2.imread gives back these bytes
        cv2.imwrite(str(path), crop)
        paths.append(str(path))
    return paths


def runtime_inputs(cfg: FacePreprocess, frames, neutral_frame=None) -> np.ndarray:
    """The runtime's path: crop store (crop in the config's order), preprocess, neutral normalisation."""
    pre = FacePreprocessor(cfg)
    s = pre.size
    faces = []
    for bgr, box in frames:
        stored = pre.crop(bgr, box)  # the FrameStore keeps this crop (BGR frame, BGR config: no flip)
        faces.append(pre.preprocess(stored, (0, 0, s, s), cfg.channel_order))
    norm = NeutralNormaliser(cfg)
    neutral = None if neutral_frame is None else pre.preprocess(neutral_frame[0], neutral_frame[1], "BGR")
    norm.reset(neutral)
    return norm.apply(np.stack(faces))


def test_both_resize_branches_are_exercised(frames):
    heights = [_window(box, f.shape[1], f.shape[0])[3] - _window(box, f.shape[1], f.shape[0])[1]
               for f, box in frames]
    assert min(heights) < SIZE < max(heights)


@pytest.mark.parametrize("neutral_norm", [True, False])
def test_runtime_face_inputs_equal_the_paper_code(frames, tmp_path: Path, neutral_norm: bool):
    cfg = reference_face_preprocess(neutral_norm=neutral_norm, max_frames=100)
    want = paper_inputs(_crop_files(frames, tmp_path, SIZE), neutral_norm)
    got = runtime_inputs(cfg, frames)
    assert got.shape == want.shape == (len(frames), 3, SIZE, SIZE)
    assert np.abs(got - want).max() <= 1e-6
    if neutral_norm:
        assert np.all(got[0] == -1.0)  # the neutral's own delta: 0 -> (0 - 127.5) / 127.5
        assert (got[1:] > 0.9).mean() > 0.05 and (got[1:] < -0.9).mean() > 0.05  # wrapped: both ends


def test_registered_neutral_face_equals_the_paper_neutral_file(frames, tmp_path: Path):
    """A speaker's neutral face file (own size, resized by the paper's code) = a registered neutral."""
    neutral_frame = frames[1]  # the 2x frame: its file is larger than 160 px (INTER_AREA)
    (tmp_path / "neutral").mkdir()
    neutral_path = _crop_files([neutral_frame], tmp_path / "neutral", None)[0]
    assert cv2.imread(neutral_path).shape[0] > SIZE
    cfg = reference_face_preprocess(neutral_norm=True, max_frames=100)
    want = paper_inputs(_crop_files(frames, tmp_path, SIZE), True, neutral_face_path=neutral_path)
    got = runtime_inputs(cfg, frames, neutral_frame=neutral_frame)
    assert np.abs(got - want).max() <= 1e-6


def test_our_preprocessing_is_not_the_papers(frames, tmp_path: Path):
    """The comparison can fail: our own preprocessing (RGB, /128, float delta) is far from it."""
    want = paper_inputs(_crop_files(frames, tmp_path, SIZE), True)
    ours = runtime_inputs(FacePreprocess(), frames)
    assert np.abs(ours - want).max() > 0.5
