"""What the server tells its observers (the session recorder, the operator view): each frame as
received, each turn as answered, each dialogue reset, (from the engine's vision worker) each
processed frame's faces, and, to observers that define the optional ``on_utterance``, each
utterance-start hint the engine accepted.

``ObservedEngine`` wraps the served engine and reports through it, so the wire modes and the
engine know nothing of observers. Every call comes from a server thread that must not wait
(frames: the frame receiver; turns and resets: the turn worker, before the reply is sent; hints:
the router thread; vision: the engine's worker), so an observer only queues the value and does
its work on its own thread.
An observer that raises is logged and dropped; the server goes on.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any, Optional, Protocol, Sequence

from ugotme.runtime.results import TurnResult
from ugotme.runtime.vision.events import FrameVision

from .engine_api import Buffer, EngineLike

log = logging.getLogger(__name__)

__all__ = ["FrameReceived", "TurnAnswered", "DialogueReset", "UtteranceBegan", "Observer", "ObservedEngine"]


@dataclass(frozen=True)
class FrameReceived:
    """A frame the engine accepted: its bytes exactly as received (copied) and its header."""

    seq: int
    timestamp: float  # the robot's stamp (frame clock, s)
    fmt: str
    width: Optional[int]  # raw formats only
    height: Optional[int]
    data: bytes
    received_at: float  # time.time() on arrival


@dataclass(frozen=True)
class TurnAnswered:
    """A turn as it was asked and the engine's answer."""

    text: str
    speaker: Optional[str]
    from_robot: bool
    start: Optional[float]
    end: float
    duration: Optional[float]
    person_id: Optional[str]
    result: TurnResult
    received_at: float  # time.time() when the engine was asked
    answered_at: float  # time.time() when it answered


@dataclass(frozen=True)
class UtteranceBegan:
    """The robot's utterance-start hint, as the engine accepted it (told only to observers that
    define ``on_utterance``: the recorder keeps it so a replay can re-send it)."""

    start: float  # frame clock, s
    person_id: Optional[str]
    received_at: float  # time.time()


@dataclass(frozen=True)
class DialogueReset:
    """The dialogue was reset: a new session begins."""

    at: float  # time.time()


class Observer(Protocol):
    """Receives the server's events (see the module docstring); must never block."""

    def on_frame(self, frame: FrameReceived) -> None: ...

    def on_vision(self, vision: FrameVision) -> None: ...

    def on_turn(self, turn: TurnAnswered) -> None: ...

    def on_reset(self, reset: DialogueReset) -> None: ...

    def on_utterance(self, hint: UtteranceBegan) -> None: ...

    def close(self) -> None:
        """The server stopped: finish the queued work (called once, after the last event)."""


class ObservedEngine:
    """An EngineLike that forwards to ``engine`` and reports what it accepted and answered."""

    def __init__(self, engine: EngineLike, observers: Sequence[Observer]) -> None:
        self.engine = engine
        self._given: tuple[Observer, ...] = tuple(observers)  # all are closed, dropped ones too
        self._observers: list[Observer] = list(observers)  # replaced, never mutated
        for obs in self._observers:
            engine.add_vision_listener(self._guarded(obs, "on_vision"))

    def _guarded(self, obs: Observer, method: str) -> Any:
        def call(value: object) -> None:
            if obs in self._observers:  # dropped after a failure, or closed: the engine still calls
                self._call(obs, method, value)
        return call

    def _call(self, obs: Observer, method: str, value: object) -> None:
        try:
            getattr(obs, method)(value)
        except Exception:
            log.exception("observer %r failed in %s; it is removed", obs, method)
            self._observers = [o for o in self._observers if o is not obs]

    def _tell(self, method: str, value: object) -> None:
        for obs in self._observers:
            self._call(obs, method, value)

    def push_frame(self, data: Buffer, timestamp: float, seq: int, fmt: str = "jpeg",
                   width: Optional[int] = None, height: Optional[int] = None) -> None:
        received = time.time()
        self.engine.push_frame(data, timestamp, seq, fmt, width, height)
        if self._observers:
            self._tell("on_frame", FrameReceived(seq, timestamp, fmt, width, height, bytes(data), received))

    def on_turn(self, text: str, start: Optional[float], end: float, speaker: Optional[str] = None,
                from_robot: bool = False, duration: Optional[float] = None,
                person_id: Optional[str] = None) -> TurnResult:
        received = time.time()
        result = self.engine.on_turn(text, start, end, speaker=speaker, from_robot=from_robot,
                                     duration=duration, person_id=person_id)
        if self._observers:
            self._tell("on_turn", TurnAnswered(text, speaker, from_robot, start, end, duration, person_id,
                                               result, received, time.time()))
        return result

    def begin_utterance(self, start: float, person_id: Optional[str] = None) -> None:
        received = time.time()
        self.engine.begin_utterance(start, person_id)
        event = UtteranceBegan(start, person_id, received)
        self._tell("on_utterance", event)

    def on_partial(self, text: str, speaker: Optional[str] = None) -> None:
        self.engine.on_partial(text, speaker=speaker)

    def reset(self) -> None:
        self.engine.reset()
        self._tell("on_reset", DialogueReset(time.time()))

    def stats(self) -> Any:
        return self.engine.stats()

    def close(self) -> None:
        """Close the observers (the caller owns, and closes, the engine itself)."""
        self._observers = []
        for obs in self._given:
            try:
                obs.close()
            except Exception:
                log.exception("observer %r failed to close", obs)

    @property
    def bundle_version(self) -> str:
        return self.engine.bundle_version

    @property
    def untrained_components(self) -> list[str]:
        return list(self.engine.untrained_components)

    @property
    def int8_fallbacks(self) -> list[str]:
        return list(self.engine.int8_fallbacks)

    @property
    def loaded_graphs(self) -> list[str]:
        return list(self.engine.loaded_graphs)

    @property
    def manifest(self) -> Any:
        return self.engine.manifest

    def add_vision_listener(self, listener: Any) -> None:
        self.engine.add_vision_listener(listener)
