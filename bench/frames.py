"""Benchmark frames made from a real face photo (the robot client's astronaut scene).

``robot_client.scene.Scene`` composes the astronaut photo (skimage's ``astronaut()``, shipped as
``robot_client/assets/astronaut.jpg``) onto a room-like canvas: a centred speaker and two smaller
distractor faces, swaying slightly so consecutive frames differ (as a real camera's would).
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

from ugotme.robot_client.scene import Scene, SceneOptions

log = logging.getLogger(__name__)

__all__ = ["scene_images", "jpeg_frames", "SIZES"]

SIZES: dict[str, tuple[int, int]] = {"640x480": (640, 480), "1280x720": (1280, 720)}
JPEG_QUALITY = 90  # the robot client's default


def scene_images(width: int, height: int, count: int) -> list[np.ndarray]:
    """``count`` consecutive scene frames, each (height, width, 3) uint8 BGR (copies)."""
    scene = Scene(SceneOptions(width=width, height=height))
    return [scene.render(i).copy() for i in range(count)]


def jpeg_frames(width: int, height: int, count: int, quality: int = JPEG_QUALITY) -> list[bytes]:
    """``count`` consecutive scene frames as JPEG bytes (the wire format of the robot camera)."""
    out = []
    for image in scene_images(width, height, count):
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
        if not ok:
            raise RuntimeError("cv2.imencode failed on a scene frame")
        out.append(buf.tobytes())
    return out
