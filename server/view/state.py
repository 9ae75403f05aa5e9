"""What the view has seen, as the server's threads report it (the Observer side): the last frames
as received, the vision worker's recent results, and the turns and resets not yet published.
Every ``on_*`` only stores a reference under a short lock; the publisher thread takes them."""

from __future__ import annotations

import threading
from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import Optional, Union

from ugotme.runtime.vision.events import FrameVision

from ..observers import DialogueReset, FrameReceived, TurnAnswered

__all__ = ["ViewState", "FramePick"]

_FRAMES_KEPT = 16  # recent frames (about 0.6 s at 25 FPS): the vision result lags its frame
_VISIONS_KEPT = 64
_PENDING_MAX = 1024  # turns/resets waiting for the publisher (it drains them every tick)


@dataclass(frozen=True)
class FramePick:
    """The frame to show and the vision result drawn over it (None: none yet).
    ``vision.seq != frame.seq`` when no recent frame had its own result (the worker lags).
    ``whole``: the latest whole-frame result when ``vision`` searched a focus region only (its
    faces outside the region are the ones the focus pass did not look for)."""

    frame: FrameReceived
    vision: Optional[FrameVision]
    whole: Optional[FrameVision] = None


class ViewState:
    """Owns the view's inputs; thread-safe (observer threads write, the publisher reads)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._frames: deque[FrameReceived] = deque(maxlen=_FRAMES_KEPT)
        self._visions: OrderedDict[tuple[int, float], FrameVision] = OrderedDict()  # (seq, stamp)
        self._latest_vision: Optional[FrameVision] = None
        self._latest_whole: Optional[FrameVision] = None  # the last result of a whole-frame pass
        self._pending: deque[Union[TurnAnswered, DialogueReset]] = deque(maxlen=_PENDING_MAX)
        self._shown_seq: Optional[int] = None
        self._shown_at: Optional[float] = None
        self._vision_of_shown: Optional[int] = None
        self.frames_seen = 0

    # --- observer side (server threads: store only) ----------------------------------------------
    def add_frame(self, frame: FrameReceived) -> None:
        with self._lock:
            self._frames.append(frame)
            self.frames_seen += 1

    def add_vision(self, vision: FrameVision) -> None:
        with self._lock:
            self._visions[(vision.seq, vision.timestamp)] = vision
            while len(self._visions) > _VISIONS_KEPT:
                self._visions.popitem(last=False)
            self._latest_vision = vision
            if vision.focus is None and vision.status == "OK":
                self._latest_whole = vision

    def add_event(self, event: Union[TurnAnswered, DialogueReset]) -> None:
        with self._lock:
            self._pending.append(event)

    # --- publisher side --------------------------------------------------------------------------
    def take_events(self) -> list[Union[TurnAnswered, DialogueReset]]:
        with self._lock:
            out = list(self._pending)
            self._pending.clear()
            return out

    def pick_frame(self) -> Optional[FramePick]:
        """The newest recent frame with its own vision result, else the newest frame with the
        latest result; None when nothing changed since the last pick."""
        with self._lock:
            if not self._frames:
                return None
            pick = next((FramePick(f, self._visions[(f.seq, f.timestamp)]) for f in reversed(self._frames)
                         if (f.seq, f.timestamp) in self._visions), None)
            if pick is None:
                pick = FramePick(self._frames[-1], self._latest_vision)
            if pick.vision is not None and pick.vision.focus is not None and self._latest_whole is not None:
                pick = FramePick(pick.frame, pick.vision, self._latest_whole)
            vision_seq = pick.vision.seq if pick.vision is not None else None
            key = (pick.frame.seq, pick.frame.received_at, vision_seq)
            if key == (self._shown_seq, self._shown_at, self._vision_of_shown):
                return None
            self._shown_seq, self._shown_at, self._vision_of_shown = key
            return pick
