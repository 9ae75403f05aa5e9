"""What the robot does with an answer: an ``ExpressionExecutor`` plays the expression, and a
``HeadTurner`` turns the head toward a sound direction when the robot reports one.

Both talk to the robot through an injected ``transport(method, params)`` callable, so they can be
tested here and wired to whatever the robot offers (on Ameca, a small script that forwards the
call to its animation/motor API).
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any, Callable, Optional, Protocol

log = logging.getLogger(__name__)

Transport = Callable[[str, dict[str, Any]], Any]

PLAY_SEQUENCE = "play_sequence"
LOOK_AT = "look_at"


class ExpressionExecutor(Protocol):
    def execute(self, expression: str, emotion: Optional[str] = None) -> None:
        """Play ``expression`` (an animation path such as
        ``Chat Expressions.dir/Chat_G2_Happy_1.project``)."""


class LoggingExecutor:
    """Logs what would be played; keeps the history (the demo and tests read it)."""

    def __init__(self) -> None:
        self.played: list[tuple[str, Optional[str]]] = []

    def execute(self, expression: str, emotion: Optional[str] = None) -> None:
        self.played.append((expression, emotion))
        log.info("play %s (%s)", expression, emotion)


class AmecaExecutor:
    """Posts ``play_sequence`` with the animation path through ``transport``. Empty or "None"
    expressions (robot turns, compat failures) play nothing."""

    def __init__(self, transport: Transport) -> None:
        self._transport = transport

    def execute(self, expression: str, emotion: Optional[str] = None) -> None:
        if not expression or expression == "None":
            return
        self._transport(PLAY_SEQUENCE, {"path": expression})


class HeadTurner:
    """Turns the head toward a sound source: ``on_sound_direction(azimuth_deg)`` posts ``look_at``
    with the azimuth (degrees, positive left, 0 straight ahead) clipped to ``max_azimuth_deg``,
    skipping changes under ``deadband_deg`` and more than one command per ``min_interval_s``,
    so the head does not jitter with noisy direction-of-arrival estimates."""

    def __init__(self, transport: Transport, deadband_deg: float = 5.0, max_azimuth_deg: float = 60.0,
                 min_interval_s: float = 0.5, clock: Callable[[], float] = time.monotonic) -> None:
        self._transport = transport
        self._deadband = deadband_deg
        self._max = max_azimuth_deg
        self._interval = min_interval_s
        self._clock = clock
        self._last_azimuth: Optional[float] = None
        self._last_time = -math.inf

    def on_sound_direction(self, azimuth_deg: float, elevation_deg: float = 0.0) -> bool:
        """Returns True when a command was posted."""
        if not math.isfinite(azimuth_deg):
            return False
        azimuth = max(-self._max, min(self._max, azimuth_deg))
        now = self._clock()
        if self._last_azimuth is not None and (abs(azimuth - self._last_azimuth) < self._deadband
                                                or now - self._last_time < self._interval):
            return False
        self._transport(LOOK_AT, {"azimuth_deg": azimuth, "elevation_deg": elevation_deg})
        self._last_azimuth, self._last_time = azimuth, now
        return True
