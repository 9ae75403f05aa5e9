"""The browsers connected to the view: one bounded outbox each, and the registry that fans events
out to them. The publisher only appends (never waits on a browser); each browser's own HTTP thread
takes from its outbox and writes, so a slow or vanished browser holds up nobody but itself."""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass
from typing import Optional

__all__ = ["Outbox", "Clients", "ClientCounts", "TooManyClients"]


class TooManyClients(Exception):
    """The view already serves its maximum number of browsers."""


class Outbox:
    """One browser's pending bytes: a bounded queue of events (oldest dropped when full) and a
    one-slot latest frame (a newer frame replaces an unsent one)."""

    def __init__(self, max_events: int) -> None:
        self._cond = threading.Condition()
        self._events: deque[bytes] = deque()
        self._max = max_events
        self._frame: Optional[bytes] = None
        self._closed = False
        self.events_dropped = 0
        self.frames_replaced = 0

    def put(self, event: bytes) -> None:
        with self._cond:
            if len(self._events) >= self._max:
                self._events.popleft()
                self.events_dropped += 1
            self._events.append(event)
            self._cond.notify()

    def put_frame(self, event: bytes) -> None:
        with self._cond:
            if self._frame is not None:
                self.frames_replaced += 1
            self._frame = event
            self._cond.notify()

    def take(self, timeout: float) -> list[bytes]:
        """Everything pending (events first, then the frame); [] after ``timeout`` or once closed."""
        with self._cond:
            if not self._closed and not self._events and self._frame is None:
                self._cond.wait(timeout)
            if self._closed:
                return []
            out = list(self._events)
            self._events.clear()
            if self._frame is not None:
                out.append(self._frame)
                self._frame = None
            return out

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        with self._cond:
            return self._closed


@dataclass
class ClientCounts:
    """The view's browser counts since start-up (``connected``: now)."""

    connected: int = 0
    served: int = 0  # streams opened
    refused_full: int = 0  # 503: max_clients reached
    dropped_slow: int = 0  # disconnected: accepted no bytes within send_timeout_s
    events_dropped: int = 0  # oldest events dropped from full outboxes (all browsers, past and present)
    frames_replaced: int = 0  # frames replaced before a browser took them (rate above what it reads)


class Clients:
    """The registry of outboxes (one lock; the fan-out is a few appends per browser)."""

    def __init__(self, max_clients: int, max_events: int) -> None:
        self._lock = threading.Lock()
        self._max_clients = max_clients
        self._max_events = max_events
        self._outboxes: list[Outbox] = []
        self._counts = ClientCounts()
        self._closed = False

    def open(self, first: list[bytes]) -> Outbox:
        """A new browser's outbox, holding ``first`` (hello, history); TooManyClients when full."""
        with self._lock:
            if self._closed or len(self._outboxes) >= self._max_clients:
                self._counts.refused_full += 1
                raise TooManyClients()
            box = Outbox(max(self._max_events, len(first)))
            for event in first:
                box.put(event)
            self._outboxes.append(box)
            self._counts.served += 1
            return box

    def release(self, box: Outbox, slow: bool = False) -> None:
        box.close()
        with self._lock:
            if box in self._outboxes:
                self._outboxes.remove(box)
                self._counts.events_dropped += box.events_dropped
                self._counts.frames_replaced += box.frames_replaced
                self._counts.dropped_slow += int(slow)

    def broadcast(self, event: bytes) -> None:
        with self._lock:
            for box in self._outboxes:
                box.put(event)

    def broadcast_frame(self, event: bytes) -> None:
        with self._lock:
            for box in self._outboxes:
                box.put_frame(event)

    def connected(self) -> int:
        with self._lock:
            return len(self._outboxes)

    def counts(self) -> ClientCounts:
        with self._lock:
            live = self._outboxes
            return ClientCounts(connected=len(live), served=self._counts.served,
                                refused_full=self._counts.refused_full, dropped_slow=self._counts.dropped_slow,
                                events_dropped=self._counts.events_dropped + sum(b.events_dropped for b in live),
                                frames_replaced=self._counts.frames_replaced + sum(b.frames_replaced for b in live))

    def close(self) -> None:
        """Close every outbox (their HTTP threads end) and refuse new ones."""
        with self._lock:
            self._closed = True
            boxes = list(self._outboxes)
        for box in boxes:
            box.close()
