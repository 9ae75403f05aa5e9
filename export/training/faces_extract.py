"""Per-utterance face sequences for training, from MELD-style clips, with the runtime's own pieces.

Torch-free. For each clip ``dia{D}_utt{U}.mp4`` the frames are read in order (every ``stride``-th),
faces are found by the runtime's MTCNN (``runtime.vision.mtcnn.FaceDetector`` over the bundle's graphs),
the active speaker is kept by the runtime's rule (``runtime.vision.active_speaker.SpeakerTrack``: the
centred confident face, then followed by overlap, so one utterance's sequence is one person), and
the face is cropped by the runtime's ``FacePreprocessor`` (box from the full frame, resized to the
manifest's crop size). The first ``max_frames`` such faces are stored as ``<clip>.npz``::

    crops       (N, S, S, 3) uint8, channel order of the manifest's FacePreprocess (RGB)
    frame_index (N,) int32   index of each crop's video frame
    boxes       (N, 4) float32 x1, y1, x2, y2 full-frame pixels
    scores      (N,) float32 detector probability
    frames_read ()  int32    video frames read (before the stride)

No pickle (``np.load(allow_pickle=False)`` reads it). A clip with no speaker face still gets a
file with N = 0, so a later run knows it was processed. Training turns crops into encoder inputs
with ``encoder_inputs`` (the manifest's scaling and neutral normalisation, as the runtime does).
"""

from __future__ import annotations

import logging
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ugotme.runtime.errors import UGotMeError
from ugotme.runtime.bundle.manifest import FacePreprocess

log = logging.getLogger(__name__)

CLIP_PATTERN = re.compile(r"^dia(\d+)_utt(\d+)\.mp4$")
FACE_FILE = "{key}.npz"

__all__ = ["ExtractError", "ExtractOptions", "ExtractSummary", "extract_clip", "extract_folder",
           "load_face_sequence", "encoder_inputs", "CLIP_PATTERN"]


class ExtractError(UGotMeError, ValueError):
    """Face extraction cannot run (missing folders, an unreadable clip, a bad face file)."""


@dataclass
class ExtractOptions:
    videos_dir: Path
    out_dir: Path
    bundle_dir: Path
    max_frames: Optional[int] = None  # None: the manifest's FacePreprocess.max_frames
    stride: int = 1
    detect_max_side: Optional[int] = 640
    threads: int = 1
    overwrite: bool = False


@dataclass
class ExtractSummary:
    clips: int = 0
    with_faces: int = 0
    without_faces: int = 0
    skipped: int = 0  # already extracted
    seconds: float = 0.0


@dataclass
class _Tools:
    detector: object
    preprocessor: object
    track_options: object
    face: FacePreprocess


def _tools(opts: ExtractOptions) -> _Tools:
    from ugotme.runtime.vision.active_speaker import TrackOptions
    from ugotme.runtime.bundle.loader import BundleOptions, open_graphs
    from ugotme.runtime.vision.face_preprocess import FacePreprocessor
    from ugotme.runtime.bundle.manifest import ROLE_ONET, ROLE_PNET, ROLE_RNET
    from ugotme.runtime.vision.mtcnn import DetectorOptions, FaceDetector
    from ugotme.runtime.bundle.sessions import SessionOptions

    session = SessionOptions(intra_op_threads=opts.threads, allow_spinning=False)
    bundle = open_graphs(Path(opts.bundle_dir), (ROLE_PNET, ROLE_RNET, ROLE_ONET),
                         BundleOptions(precision="fp32", default_session=session))
    detector = FaceDetector.from_bundle(bundle, DetectorOptions(detect_max_side=opts.detect_max_side))
    face = bundle.manifest.face
    return _Tools(detector, FacePreprocessor(face), TrackOptions.from_config(face), face)


def extract_clip(path: Path, tools: _Tools, *, max_frames: int, stride: int = 1) -> dict[str, np.ndarray]:
    """The active speaker's face sequence of one clip (arrays as in the module docstring)."""
    import cv2

    from ugotme.runtime.vision.active_speaker import SpeakerTrack

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ExtractError(f"{path}: cannot open the video")
    track = SpeakerTrack(tools.track_options)
    size = tools.face.crop_size
    crops = np.zeros((max_frames, size, size, 3), np.uint8)
    frame_index = np.zeros(max_frames, np.int32)
    boxes = np.zeros((max_frames, 4), np.float32)
    scores = np.zeros(max_frames, np.float32)
    n, read = 0, 0
    try:
        while n < max_frames:
            ok, frame = cap.read()  # BGR uint8
            if not ok:
                break
            read += 1
            if (read - 1) % stride:
                continue
            faces = tools.detector.detect(frame, "BGR")
            k = track.update(faces, frame.shape[1])
            if k is None:
                continue
            crop = tools.preprocessor.crop(frame, faces[k].box)  # BGR, like the frame
            crops[n] = crop[:, :, ::-1] if tools.face.channel_order == "RGB" else crop
            frame_index[n] = read - 1
            boxes[n] = faces[k].box
            scores[n] = faces[k].score
            n += 1
    finally:
        cap.release()
    return {"crops": crops[:n], "frame_index": frame_index[:n], "boxes": boxes[:n], "scores": scores[:n],
            "frames_read": np.int32(read)}


def extract_folder(opts: ExtractOptions) -> ExtractSummary:
    """Extract every ``dia{D}_utt{U}.mp4`` of ``opts.videos_dir`` into ``opts.out_dir``."""
    videos = Path(opts.videos_dir)
    if not videos.is_dir():
        raise ExtractError(f"videos folder {videos} does not exist")
    if opts.stride < 1:
        raise ExtractError(f"stride must be >= 1, got {opts.stride}")
    clips = sorted(p for p in videos.iterdir() if CLIP_PATTERN.match(p.name))
    if not clips:
        raise ExtractError(f"{videos}: no clips named dia<D>_utt<U>.mp4")
    out = Path(opts.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tools = _tools(opts)
    max_frames = opts.max_frames or tools.face.max_frames
    summary = ExtractSummary()
    t0 = time.monotonic()
    for i, clip in enumerate(clips):
        target = out / FACE_FILE.format(key=clip.stem)
        summary.clips += 1
        if target.is_file() and not opts.overwrite:
            summary.skipped += 1
            continue
        arrays = extract_clip(clip, tools, max_frames=max_frames, stride=opts.stride)
        tmp = target.with_name(target.stem + ".tmp.npz")
        np.savez_compressed(tmp, **arrays)
        tmp.replace(target)
        if len(arrays["crops"]):
            summary.with_faces += 1
        else:
            summary.without_faces += 1
        if (i + 1) % 50 == 0 or i + 1 == len(clips):
            log.info("extract-faces: %d/%d clips (%.0f s)", i + 1, len(clips), time.monotonic() - t0)
    summary.seconds = time.monotonic() - t0
    return summary


def load_face_sequence(faces_dir: Path, key: str) -> Optional[np.ndarray]:
    """(N, S, S, 3) uint8 crops of utterance ``key`` (``dia{D}_utt{U}``), or None without a file."""
    path = Path(faces_dir) / FACE_FILE.format(key=key)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            crops = data["crops"]
    except (OSError, ValueError, KeyError) as exc:
        raise ExtractError(f"{path}: not a face-sequence file: {exc}") from exc
    if crops.ndim != 4 or crops.shape[3] != 3 or crops.dtype != np.uint8:
        raise ExtractError(f"{path}: crops must be (N, S, S, 3) uint8, got {crops.shape} {crops.dtype}")
    return crops


def encoder_inputs(crops: np.ndarray, cfg: FacePreprocess) -> np.ndarray:
    """Face-encoder inputs of one utterance, as the runtime computes them.

    crops: (N, S, S, 3) uint8 in ``cfg.channel_order``. Returns (N, 3, S, S) float32:
    ``(x - pixel_offset) * pixel_scale``, then neutral normalisation (delta against the first face
    for "delta_first_face"), via the runtime's NeutralNormaliser.
    """
    from ugotme.runtime.vision.face_preprocess import NeutralNormaliser

    if crops.ndim != 4 or crops.shape[1:] != (cfg.crop_size, cfg.crop_size, 3):
        raise ExtractError(f"crops must be (N, {cfg.crop_size}, {cfg.crop_size}, 3), got {crops.shape}")
    x = (crops.transpose(0, 3, 1, 2).astype(np.float32) - np.float32(cfg.pixel_offset)) * np.float32(cfg.pixel_scale)
    norm = NeutralNormaliser(cfg)
    norm.reset()
    return norm.apply(np.ascontiguousarray(x))
