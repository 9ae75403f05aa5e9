"""Test helpers for the runtime vision tests: real-photo scenes and a shared MTCNN detector.

Scenes are composed from the astronaut photo (skimage.data.astronaut(), a real face photo): her
head centred on a 1280x720 canvas (the robot's camera size) plus copies at the sides as
distractor faces. The ``mtcnn_dir`` fixture gives the real MTCNN graphs, exported once per test
session (conftest.py's ``mtcnn_graphs``; needs torch: it skips cleanly without the export extra).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from ugotme.runtime.bundle.manifest import ROLE_ONET, ROLE_PNET, ROLE_RNET

MTCNN_ROLES = (ROLE_PNET, ROLE_RNET, ROLE_ONET)
SCENE_W, SCENE_H = 1280, 720


def astronaut_rgb() -> np.ndarray:
    """(512, 512, 3) uint8 RGB."""
    from skimage import data

    return np.ascontiguousarray(data.astronaut())


def head_rgb() -> np.ndarray:
    """The astronaut's head and shoulders, (240, 220, 3) uint8 RGB (one face in it)."""
    return np.ascontiguousarray(astronaut_rgb()[20:260, 120:340])


def canvas(width: int = SCENE_W, height: int = SCENE_H) -> np.ndarray:
    """A plain horizontal-gradient background, (height, width, 3) uint8 (no face)."""
    out = np.empty((height, width, 3), np.uint8)
    out[:] = np.linspace(60, 190, width).astype(np.uint8)[None, :, None]
    return out


def paste(image: np.ndarray, patch: np.ndarray, x: int, y: int) -> tuple[int, int, int, int]:
    """Paste ``patch`` with its top-left corner at (x, y) (clipped); returns the pasted x1, y1, x2, y2."""
    h, w = patch.shape[:2]
    x0, y0 = max(x, 0), max(y, 0)
    x1, y1 = min(x + w, image.shape[1]), min(y + h, image.shape[0])
    image[y0:y1, x0:x1] = patch[y0 - y:y1 - y, x0 - x:x1 - x]
    return x0, y0, x1, y1


def scaled_head(scale: float) -> np.ndarray:
    head = head_rgb()
    return cv2.resize(head, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_CUBIC)


def speaker_scene(side_scales: tuple[float, float] = (0.6, 1.5)) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """1280x720 RGB scene: the head centred (scale 1), a copy of ``side_scales[0]`` on the left
    and one of ``side_scales[1]`` on the right. Returns (image, pasted region of the centre head)."""
    img = canvas()
    head = head_rgb()
    centre = paste(img, head, SCENE_W // 2 - head.shape[1] // 2, 200)
    left = scaled_head(side_scales[0])
    paste(img, left, 40, 120)
    right = scaled_head(side_scales[1])
    paste(img, right, SCENE_W - right.shape[1] - 20, 80)
    return img, centre


def region_centre_x(region: tuple[int, int, int, int]) -> float:
    return (region[0] + region[2]) / 2.0


@pytest.fixture(scope="module")
def mtcnn_dir(mtcnn_graphs: Path) -> Path:
    """A folder with the real MTCNN graphs (mtcnn_pnet.onnx, ...): the session's one export
    (``mtcnn_graphs`` in conftest.py); read or copy from it, never write into it."""
    return mtcnn_graphs


def mtcnn_sessions(folder: Path, threads: int = 2) -> tuple:
    from ugotme.runtime.bundle.sessions import SessionOptions, make_session

    opts = SessionOptions(intra_op_threads=threads)
    return tuple(make_session(folder / f"{role}.onnx", opts) for role in MTCNN_ROLES)
