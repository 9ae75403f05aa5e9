"""The Engine's counters: its own turn counts, and the snapshot merged from every stage's."""

from __future__ import annotations

import threading
from dataclasses import asdict, dataclass, field
from typing import Optional, Sequence

from ugotme.runtime.frames.store import VisionCounters
from ugotme.runtime.frames.ring import FrameRing
from ugotme.runtime.vision.face_speculation import SpeculationCounters
from ugotme.runtime.text.speculation import PartialCounters
from ugotme.runtime.turn.dialogue import DialogueCounters

__all__ = ["EngineStats", "TurnCounters"]


@dataclass
class TurnCounters:
    """Counts of turns (the other counters belong to their stages)."""

    turns: int = 0  # answered turns, human and robot
    robot_turns: int = 0
    turn_errors: int = 0  # turns refused with TurnError
    frames_tail: int = 0  # frames processed at the end of a turn rather than streamed
    faces_encoded_tail: int = 0
    faces_reused: int = 0  # speculative worker encodings reused by a turn


class TurnTally:
    """Owns the TurnCounters (turns and stats() may run on different threads)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counters = TurnCounters()

    def add(self, **deltas: int) -> None:
        with self._lock:
            for name, delta in deltas.items():
                setattr(self._counters, name, getattr(self._counters, name) + delta)

    def snapshot(self) -> TurnCounters:
        with self._lock:
            return TurnCounters(**asdict(self._counters))


@dataclass
class EngineStats(VisionCounters, SpeculationCounters, TurnCounters, PartialCounters, DialogueCounters):
    """Counters since start-up (a snapshot merged from each stage's own)."""

    frames_received: int = 0
    frames_refused: int = 0  # push_frame raised FrameDecodeError (oversized, bad raw size, format)
    out_of_order_frames: int = 0
    worker_running: bool = False
    frames_parked: int = 0  # units the vision worker parked mid-way (at a yield point) for a turn
    untrained_components: list[str] = field(default_factory=list)
    graph_precision: dict[str, str] = field(default_factory=dict)  # role -> precision loaded
    int8_fallbacks: list[str] = field(default_factory=list)  # roles whose int8 failed its self-check here

    @classmethod
    def merge(cls, ring: FrameRing, vision: VisionCounters, speculation: SpeculationCounters,
              turns: TurnCounters, dialogue: DialogueCounters, worker_running: bool, untrained: list[str],
              partials: PartialCounters = PartialCounters(), frames_parked: int = 0,
              graph_precision: Optional[dict[str, str]] = None,
              int8_fallbacks: Sequence[str] = ()) -> "EngineStats":
        return cls(**asdict(vision), **asdict(speculation), **asdict(turns), **asdict(partials),
                   frames_parked=frames_parked,
                   frames_received=ring.received, frames_refused=ring.refused,
                   out_of_order_frames=ring.out_of_order, **asdict(dialogue), worker_running=worker_running,
                   untrained_components=list(untrained), graph_precision=dict(graph_precision or {}),
                   int8_fallbacks=list(int8_fallbacks))
