"""What the vision worker found in one frame, handed to listeners (the operator view) as it goes.

A listener is called on the vision worker's thread after each processed frame, so it must only
store or queue the value (never block, never touch the engine); an exception in one is logged and
that listener is dropped.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

from ugotme.runtime.results import FaceBox

__all__ = ["FrameVision", "VisionListener"]

Box = tuple[float, float, float, float]


@dataclass(frozen=True)
class FrameVision:
    """One processed frame: every detected face, the active speaker's index (None: no candidate)
    and the region detection ran in (None: the whole frame; a refined frame: the box O-Net looked at)."""

    seq: int
    timestamp: float
    status: str  # a FrameStatus name: "OK", "DECODE_ERROR", "DROPPED"
    width: int
    height: int
    faces: tuple[FaceBox, ...]
    active: Optional[int]
    focus: Optional[Box]


VisionListener = Callable[[FrameVision], None]
