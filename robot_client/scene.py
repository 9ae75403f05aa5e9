"""A synthetic robot's-eye scene made from a real face photo, for the demo and tests.

The photo is ``assets/astronaut.jpg`` (NASA's portrait of Eileen Collins, public domain, as shipped
by scikit-image as ``skimage.data.astronaut()``; re-encoded at JPEG quality 90). The scene puts her
head and shoulders in the middle of a 1280x720 frame (the active speaker: the robot turned its head
toward the voice) and two smaller copies at the sides (distractors: mirrored, one greyed), over a
wall-and-furniture background, with a slight sway so consecutive frames differ.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from typing import Optional

import cv2
import numpy as np

ASSET = "astronaut.jpg"
HEAD_ROWS = slice(20, 260)  # head and shoulders inside the 512x512 photo (one face)
HEAD_COLS = slice(120, 340)


def load_photo() -> np.ndarray:
    """The asset photo, (512, 512, 3) uint8 BGR."""
    data = resources.files("ugotme.robot_client").joinpath("assets", ASSET).read_bytes()
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise FileNotFoundError(f"robot_client/assets/{ASSET} is missing or unreadable")
    return image


@dataclass(frozen=True)
class SceneOptions:
    width: int = 1280
    height: int = 720
    speaker_scale: float = 1.4  # head height about 336 px at 720p
    distractor_scale: float = 0.8
    sway_px: float = 6.0  # amplitude of the slight motion
    period_frames: int = 50  # one sway cycle (2 s at 25 FPS)


class Scene:
    """Renders frame ``i`` of the scene: (height, width, 3) uint8 BGR. Deterministic in ``i``."""

    def __init__(self, options: Optional[SceneOptions] = None) -> None:
        self.options = opts = options or SceneOptions()
        head = load_photo()[HEAD_ROWS, HEAD_COLS]
        self._speaker = _scaled(head, opts.speaker_scale * opts.height / 720)
        side = _scaled(head[:, ::-1], opts.distractor_scale * opts.height / 720)
        grey = cv2.cvtColor(cv2.cvtColor(side, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)
        self._left, self._right = side, grey
        self._background = _background(opts.width, opts.height)
        self._frame = np.empty_like(self._background)

    def speaker_centre_x(self) -> float:
        return self.options.width / 2.0

    def render(self, i: int) -> np.ndarray:
        """Frame ``i``; the returned array is reused by the next call (copy it to keep it)."""
        opts = self.options
        phase = 2.0 * math.pi * (i % opts.period_frames) / opts.period_frames
        dx, dy = int(round(opts.sway_px * math.sin(phase))), int(round(opts.sway_px * 0.5 * math.cos(phase)))
        out = self._frame
        out[:] = self._background
        h, w = self._speaker.shape[:2]
        _paste(out, self._speaker, opts.width // 2 - w // 2 + dx, opts.height - h - 40 + dy)
        _paste(out, self._left, int(0.05 * opts.width) - dx, int(0.3 * opts.height))
        rw = self._right.shape[1]
        _paste(out, self._right, int(0.95 * opts.width) - rw + dx // 2, int(0.25 * opts.height))
        return out


def _scaled(image: np.ndarray, scale: float) -> np.ndarray:
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_CUBIC
    return np.ascontiguousarray(cv2.resize(image, None, fx=scale, fy=scale, interpolation=interp))


def _background(width: int, height: int) -> np.ndarray:
    """A lit wall with a floor and two shelves (clutter the face crops must exclude), BGR."""
    out = np.empty((height, width, 3), np.uint8)
    out[:] = np.linspace(70, 170, width, dtype=np.float32).astype(np.uint8)[None, :, None]
    out[int(0.8 * height):] = (40, 60, 80)
    cv2.rectangle(out, (int(0.22 * width), int(0.15 * height)), (int(0.36 * width), int(0.55 * height)),
                  (30, 70, 110), thickness=-1)
    cv2.rectangle(out, (int(0.66 * width), int(0.6 * height)), (int(0.8 * width), int(0.78 * height)),
                  (90, 90, 40), thickness=-1)
    return out


def _paste(image: np.ndarray, patch: np.ndarray, x: int, y: int) -> None:
    h, w = patch.shape[:2]
    x0, y0 = max(x, 0), max(y, 0)
    x1, y1 = min(x + w, image.shape[1]), min(y + h, image.shape[0])
    if x1 > x0 and y1 > y0:
        image[y0:y1, x0:x1] = patch[y0 - y:y1 - y, x0 - x:x1 - x]
