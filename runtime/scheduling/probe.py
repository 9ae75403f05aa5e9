"""A probe: called at every yield point and lock boundary of the engine's threads, with its name.

Production runs use ``no_probe``; the schedule fuzz test passes one that sleeps a seeded random
while, so that hundreds of interleavings are tried."""

from __future__ import annotations

from typing import Callable

__all__ = ["Probe", "no_probe"]

Probe = Callable[[str], None]


def no_probe(point: str) -> None:
    """The default probe: nothing."""
