"""The one offline input path into an Engine, shared by `ugotme infer` (a video and a turns file)
and `ugotme replay` (a recorded session): a sequence of frames, turns and resets is fed in order,
and each turn is answered once the frames before it are in (and, with the worker on, processed,
as a host fast enough for every frame would have done)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Optional, Union

from ugotme.runtime.errors import UGotMeError
from ugotme.runtime.results import TurnResult

log = logging.getLogger(__name__)

__all__ = ["FrameInput", "TurnInput", "HintInput", "ResetInput", "TurnOutcome", "FeedItem", "feed"]


@dataclass(frozen=True)
class FrameInput:
    """One frame as the robot sends it: JPEG bytes or raw pixels (fmt "bgr8"/"rgb8" with size)."""

    data: Any  # bytes-like or (H, W, 3) uint8 array
    timestamp: float
    seq: int
    fmt: str = "jpeg"
    width: Optional[int] = None
    height: Optional[int] = None


@dataclass(frozen=True)
class TurnInput:
    """One dialogue turn as asked; ``tag`` says where it came from (a line, a recorded turn)."""

    text: str
    start: Optional[float]
    end: float
    speaker: Optional[str] = None
    from_robot: bool = False
    duration: Optional[float] = None
    person_id: Optional[str] = None
    tag: Any = None


@dataclass(frozen=True)
class HintInput:
    """The robot's utterance-start hint (``Engine.begin_utterance``)."""

    start: float
    person_id: Optional[str] = None


@dataclass(frozen=True)
class ResetInput:
    """A dialogue reset (a new session)."""


FeedItem = Union[FrameInput, TurnInput, HintInput, ResetInput]


@dataclass(frozen=True)
class TurnOutcome:
    """A turn and its answer, or the error that refused it (``result`` None)."""

    turn: TurnInput
    result: Optional[TurnResult]
    error: Optional[str] = None


def feed(engine: Any, items: Iterable[FeedItem], on_turn: Callable[[TurnOutcome], None],
         idle_timeout: float = 600.0, pace: bool = False) -> int:
    """Feed ``items`` to ``engine`` in order; ``on_turn`` gets each turn's outcome as it is answered.
    ``pace``: wait for the worker after every frame and hint too, so a worker that strides under
    load never sees a backlog (a live server that kept up). Returns the number of frames pushed.
    A refused frame or hint is logged and skipped."""
    frames = 0
    for item in items:
        if isinstance(item, FrameInput):
            try:
                engine.push_frame(item.data, item.timestamp, item.seq, item.fmt, item.width, item.height)
            except UGotMeError as exc:
                log.warning("frame %d at %.3f s refused: %s", item.seq, item.timestamp, exc)
                continue
            frames += 1
            if pace:
                engine.wait_idle(timeout=idle_timeout)
        elif isinstance(item, HintInput):
            try:
                engine.begin_utterance(item.start, item.person_id)
            except UGotMeError as exc:
                log.warning("utterance start %.3f s refused: %s", item.start, exc)
                continue
            if pace:
                engine.wait_idle(timeout=idle_timeout)
        elif isinstance(item, TurnInput):
            engine.wait_idle(timeout=idle_timeout)  # offline: the worker catches up first
            try:
                result = engine.on_turn(item.text, item.start, item.end, speaker=item.speaker,
                                        from_robot=item.from_robot, duration=item.duration,
                                        person_id=item.person_id)
            except UGotMeError as exc:
                on_turn(TurnOutcome(item, None, str(exc)))
                continue
            on_turn(TurnOutcome(item, result))
        else:
            engine.reset()
    return frames
