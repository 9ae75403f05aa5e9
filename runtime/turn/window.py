"""A turn's time window on the frame clock, checked where a turn enters."""

from __future__ import annotations

import math
import numbers
from typing import Optional

from ugotme.runtime.errors import TurnError

__all__ = ["turn_window", "finite_seconds"]


def finite_seconds(value: object, what: str) -> float:
    """``value`` as float seconds; TurnError unless it is a finite real number (bools refused)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise TurnError(f"{what} {value!r} is not a finite number of seconds")
    return float(value)


def turn_window(start: Optional[float], end: float, duration: Optional[float]) -> tuple[float, float]:
    """A turn's (start, end); ``start`` None: ``end - duration``. Raises TurnError."""
    end = finite_seconds(end, "turn end")
    if start is None:
        if duration is None:
            raise TurnError("a turn needs start or duration")
        d = finite_seconds(duration, "turn duration")
        if d < 0:
            raise TurnError(f"turn duration {d} is negative")
        start = end - d
    start = finite_seconds(start, "turn start")
    if start > end:
        raise TurnError(f"turn start {start} is after its end {end}")
    return start, end
