"""Frame sources for the robot client: an OpenCV camera, a video file, a folder of images, or the
synthetic scene. Each yields (H, W, 3) uint8 BGR images; ``None`` means the source has ended."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Optional, Protocol

import cv2
import numpy as np

from .scene import Scene, SceneOptions

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
SOURCE_KINDS = ("scene", "camera", "video", "folder")


class SourceError(OSError):
    """A frame source could not be opened."""


class FrameSource(Protocol):
    def read(self) -> Optional[np.ndarray]:
        """The next frame, (H, W, 3) uint8 BGR, or None at the end."""

    def close(self) -> None: ...


class CameraSource:
    """An OpenCV capture device by index (the robot's eye camera on a V4L2 device)."""

    def __init__(self, index: int, width: Optional[int] = None, height: Optional[int] = None) -> None:
        self._cap = cv2.VideoCapture(index)
        if not self._cap.isOpened():
            raise SourceError(f"camera {index} cannot be opened")
        if width and height:
            self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
            self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)

    def read(self) -> Optional[np.ndarray]:
        ok, frame = self._cap.read()
        return frame if ok else None

    def close(self) -> None:
        self._cap.release()


class VideoSource:
    """A video file, optionally looped."""

    def __init__(self, path: Path, loop: bool = False) -> None:
        self._path = str(path)
        self._loop = loop
        self._cap = cv2.VideoCapture(self._path)
        if not self._cap.isOpened():
            raise SourceError(f"{path}: cannot be opened as a video")

    def read(self) -> Optional[np.ndarray]:
        ok, frame = self._cap.read()
        if not ok and self._loop:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, frame = self._cap.read()
        return frame if ok else None

    def close(self) -> None:
        self._cap.release()


class FolderSource:
    """Images of a folder in name order, optionally looped (unreadable files are skipped)."""

    def __init__(self, folder: Path, loop: bool = False) -> None:
        self._files = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self._files:
            raise SourceError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
        self._loop = loop
        self._i = 0

    def read(self) -> Optional[np.ndarray]:
        for _ in range(len(self._files)):
            if self._i >= len(self._files):
                if not self._loop:
                    return None
                self._i = 0
            path = self._files[self._i]
            self._i += 1
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if image is not None:
                return image
            log.warning("%s: not an image, skipped", path)
        return None

    def close(self) -> None:
        pass


class SceneSource:
    """The synthetic scene (scene.py); endless unless ``frames`` is given."""

    def __init__(self, options: Optional[SceneOptions] = None, frames: Optional[int] = None) -> None:
        self._scene = Scene(options)
        self._limit = frames
        self._i = 0

    def read(self) -> Optional[np.ndarray]:
        if self._limit is not None and self._i >= self._limit:
            return None
        frame = self._scene.render(self._i)
        self._i += 1
        return frame

    def close(self) -> None:
        pass


def open_source(spec: str, loop: bool = True, width: Optional[int] = None,
                height: Optional[int] = None) -> FrameSource:
    """``scene`` | ``camera:INDEX`` | ``video:PATH`` | ``folder:PATH`` -> a FrameSource."""
    kind, _, arg = spec.partition(":")
    if kind == "scene":
        opts = SceneOptions(width=width or 1280, height=height or 720)
        return SceneSource(opts)
    if kind == "camera":
        try:
            index = int(arg or "0")
        except ValueError as exc:
            raise SourceError(f"camera index {arg!r} is not an integer") from exc
        return CameraSource(index, width, height)
    if kind == "video":
        return VideoSource(Path(arg), loop=loop)
    if kind == "folder":
        return FolderSource(Path(arg), loop=loop)
    raise SourceError(f"unknown source {spec!r}; use one of: scene, camera:N, video:PATH, folder:PATH")
