"""A small stand-in for ``ugotme.runtime.engine.Engine`` (the API in server/engine_api.py), so the
server and robot-client tests run without a bundle. It really decodes frames (runtime/frames/decode.py),
keeps a dialogue context, picks frames by timestamp and can simulate inference time."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Optional

from ugotme.runtime.errors import FrameDecodeError, TurnError
from ugotme.runtime.frames.decode import FORMAT_JPEG, decode_frame, normalise_format
from ugotme.runtime.bundle.manifest import GRAPH_ROLES, LABELS
from ugotme.runtime.results import StageTimings, TurnResult

KEYWORDS = {"happy": "joy", "great": "joy", "sad": "sadness", "angry": "anger", "wow": "surprise",
            "scared": "fear", "gross": "disgust"}
ANIMATIONS = {"neutral": "Chat_G2_Neutral", "joy": "Chat_G2_Happy_1", "sadness": "Chat_G2_Sad_1",
              "anger": "Chat_G2_Angry_1", "surprise": "Chat_G2_Surprised_1", "fear": "Chat_G2_Fear_1",
              "disgust": "Chat_G2_Dislike_1"}


def animation_for(emotion: str) -> str:
    return f"Chat Expressions.dir/{ANIMATIONS[emotion]}.project"


@dataclass
class FakeStats:
    frames_received: int = 0
    frames_decoded: int = 0
    decode_errors: int = 0
    turns: int = 0


@dataclass
class Call:
    kind: str  # "turn" | "reset" | "utterance_start" (speaker holds its person_id) | "partial"
    text: str = ""
    start: Optional[float] = None
    end: Optional[float] = None
    duration: Optional[float] = None
    from_robot: bool = False
    speaker: Optional[str] = None
    context: list[str] = field(default_factory=list)


class FakeEngine:
    def __init__(self, turn_delay_s: float = 0.0, untrained: tuple[str, ...] = ("fusion",),
                 decode: bool = True) -> None:
        self.turn_delay_s = turn_delay_s
        self._untrained = list(untrained)
        self._decode = decode
        self._lock = threading.Lock()
        self._frames: list[tuple[float, int]] = []  # (timestamp, seq) of frames decoded
        self._context: list[str] = []
        self._turn = 0
        self._stats = FakeStats()
        self.calls: list[Call] = []
        self.frame_threads: set[str] = set()
        self.closed = False
        self.vision_listeners: list = []

    @property
    def bundle_version(self) -> str:
        return "fake-1"

    @property
    def untrained_components(self) -> list[str]:
        return list(self._untrained)

    @property
    def int8_fallbacks(self) -> list[str]:
        return []

    @property
    def loaded_graphs(self) -> list[str]:
        return list(GRAPH_ROLES)

    @property
    def manifest(self) -> None:
        return None

    def add_vision_listener(self, listener) -> None:
        self.vision_listeners.append(listener)

    def push_frame(self, data, timestamp: float, seq: int, fmt: str = "jpeg",
                   width: Optional[int] = None, height: Optional[int] = None) -> None:
        fmt = normalise_format(fmt)  # raises FrameDecodeError for an unknown format
        with self._lock:
            self._stats.frames_received += 1
            self.frame_threads.add(threading.current_thread().name)
        if fmt != FORMAT_JPEG:
            decode_frame(data, fmt, width, height)  # wrong raw size raises, as the engine does
        elif self._decode:
            try:
                decode_frame(data, fmt, width, height)
            except FrameDecodeError:  # the real engine finds corrupt JPEGs later, and counts them
                with self._lock:
                    self._stats.decode_errors += 1
                return
        with self._lock:
            self._stats.frames_decoded += 1
            self._frames.append((timestamp, seq))
            del self._frames[:-640]

    def on_turn(self, text: str, start: Optional[float], end: float, speaker: Optional[str] = None,
                from_robot: bool = False, duration: Optional[float] = None,
                person_id: Optional[str] = None) -> TurnResult:
        if not text.strip():
            raise TurnError("empty turn text")
        if start is None and duration is None:  # as the runtime Engine
            raise TurnError("a turn needs start or duration")
        t0 = time.perf_counter()
        with self._lock:
            self.calls.append(Call("turn", text, start, end, duration, from_robot, speaker,
                                   list(self._context)))
            self._context.append(text)
            self._turn += 1
            turn_id = self._turn
            lo = start if start is not None else end - (duration or 0.0)
            in_window = sum(1 for ts, _ in self._frames if lo <= ts <= end)
        if from_robot:
            return TurnResult(turn_id, None, {}, None, False, 0, in_window, 0, True,
                              self.bundle_version, self.untrained_components)
        time.sleep(self.turn_delay_s)
        emotion = next((e for k, e in KEYWORDS.items() if k in text.lower()), "neutral")
        probs = {label: (0.7 if label == emotion else 0.05) for label in LABELS}
        total = (time.perf_counter() - t0) * 1000.0
        return TurnResult(turn_id, emotion, probs, animation_for(emotion), in_window > 0,
                          min(in_window, 100), in_window, max(0, in_window - 100), False,
                          self.bundle_version, self.untrained_components,
                          StageTimings(fusion_ms=total, total_ms=total))

    def begin_utterance(self, start: float, person_id: Optional[str] = None) -> None:
        if start != start:  # NaN: as the runtime Engine
            raise TurnError("utterance start is not a finite number")
        with self._lock:
            self.calls.append(Call("utterance_start", start=start, speaker=person_id))

    def on_partial(self, text: str, speaker: Optional[str] = None) -> None:
        if not text.strip():
            raise TurnError("empty partial text")
        with self._lock:
            self.calls.append(Call("partial", text, speaker=speaker))

    def reset(self) -> None:
        with self._lock:
            self.calls.append(Call("reset"))
            self._context.clear()

    def stats(self) -> FakeStats:
        with self._lock:
            return FakeStats(**vars(self._stats))

    def close(self) -> None:
        self.closed = True

    def context(self) -> list[str]:
        with self._lock:
            return list(self._context)

    def turn_calls(self) -> list[Call]:
        with self._lock:
            return [c for c in self.calls if c.kind == "turn"]
