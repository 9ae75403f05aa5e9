"""Where the detector and the face encoder may yield to a turn: given to them at construction."""

from __future__ import annotations

from typing import Protocol

__all__ = ["NO_YIELD", "YieldPoint"]


class YieldPoint(Protocol):
    """Asked by the detector between cascade stages and by the encoder before each batch."""

    def pause_here(self, in_encode: bool) -> None:
        """Park here while a turn holds the cores (``in_encode``: before an encoder batch)."""

    def hurried(self) -> bool:
        """A turn waits on the batch in hand (its core is idle): split the batch over both cores."""


class _NoYield:
    """Outside an Engine (the detect command, tests, export gates): never yields, never hurried."""

    def pause_here(self, in_encode: bool) -> None:
        return None

    def hurried(self) -> bool:
        return False


NO_YIELD: YieldPoint = _NoYield()
