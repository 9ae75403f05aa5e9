"""A one-line progress bar on a terminal (stderr): tasks and turns done, elapsed time, ETA. The
command line makes one only when the stream is a terminal; redirected output gets nothing."""

from __future__ import annotations

import logging
from typing import Any, Optional, TextIO

log = logging.getLogger(__name__)

__all__ = ["ProgressBar", "progress_bar_for"]

WIDTH = 24


def _clock(seconds: float) -> str:
    s = int(max(0.0, seconds) + 0.5)
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


class ProgressBar:
    """Redraws one line per update (``\\r``); ``close`` ends it with a newline. ``unit``: what a
    task is called (a replay task is one session through one bundle)."""

    def __init__(self, stream: TextIO, unit: str = "sessions") -> None:
        self.stream = stream
        self.unit = unit
        self._drawn = False

    def __call__(self, p: Any) -> None:
        """Draw ``p`` (anything with tasks_done, tasks, turns_done, turns, elapsed_s)."""
        frac = p.tasks_done / p.tasks if p.tasks else 1.0
        filled = int(WIDTH * frac)
        eta = p.elapsed_s * (1.0 - frac) / frac if frac > 0 else 0.0
        self.stream.write(f"\r[{'#' * filled}{'.' * (WIDTH - filled)}] {p.tasks_done}/{p.tasks} {self.unit}, "
                          f"{p.turns_done}/{p.turns} turns, {_clock(p.elapsed_s)} elapsed, ETA {_clock(eta)} ")
        self.stream.flush()
        self._drawn = True

    def close(self) -> None:
        if self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False


def progress_bar_for(stream: TextIO, unit: str = "sessions") -> Optional[ProgressBar]:
    """A bar on ``stream`` when it is a terminal, else None."""
    try:
        tty = stream.isatty()
    except (AttributeError, ValueError):
        tty = False
    return ProgressBar(stream, unit) if tty else None
