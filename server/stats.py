"""Server counters and a latency window, safe to update from the server's threads."""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections import Counter, deque
from typing import Any, Callable, Optional

import numpy as np

from ugotme.wire.protocol import ErrorCode


def percentiles(values_ms: "list[float]") -> dict[str, float]:
    """p50/p95/p99/mean/max of ``values_ms`` (milliseconds) and their count; zeros when empty."""
    if not values_ms:
        return {"count": 0.0, "p50": 0.0, "p95": 0.0, "p99": 0.0, "mean": 0.0, "max": 0.0}
    arr = np.asarray(values_ms, dtype=np.float64)
    p50, p95, p99 = np.percentile(arr, [50, 95, 99])
    return {"count": float(arr.size), "p50": float(p50), "p95": float(p95), "p99": float(p99),
            "mean": float(arr.mean()), "max": float(arr.max())}


MAX_SEQ_GAP = 1 << 24  # frames: a gap beyond this (7.7 days at 25 FPS) is not counted as drops


class ServerStats:
    """Counts what the server received, dropped, served and refused.

    Frames dropped are counted from sequence gaps per frame stream (``frame_id``): the sender's
    own drops (its high-water mark) and any loss in between show up as missing sequence numbers.
    """

    def __init__(self, latency_window: int = 1000) -> None:
        self._lock = threading.Lock()
        self._started = time.monotonic()
        self.frames_received = 0
        self.frames_dropped = 0
        self.frames_rejected = 0
        self.turns_served = 0
        self.turns_failed = 0
        self.turns_queued = 0
        self.errors: Counter[str] = Counter()
        self._last_seq: dict[str, int] = {}
        self._latency: deque[float] = deque(maxlen=latency_window)
        self._recording: Optional[Callable[[], dict[str, Any]]] = None

    def report_recording(self, snapshot: Callable[[], dict[str, Any]]) -> None:
        """Include ``snapshot()`` (the recorder's counters, which it owns) as ``recording``."""
        self._recording = snapshot

    def frame(self, frame_id: str, seq: Optional[int]) -> None:
        """One frame accepted; ``seq`` None for streams without sequence numbers (compat mode)."""
        with self._lock:
            self.frames_received += 1
            if seq is None:
                return
            last = self._last_seq.get(frame_id)
            if last is not None and last + 1 < seq <= last + MAX_SEQ_GAP:
                self.frames_dropped += seq - last - 1
            # A seq at or below the last one, or a jump no real stream makes, means the sender
            # restarted (or lies): start counting afresh, so the count stays a 64-bit wire integer.
            self._last_seq[frame_id] = seq

    def error(self, code: ErrorCode, frame: bool = False) -> None:
        """One malformed or failed message; ``frame``: it came on the frame socket (a frame whose
        payload is unusable, ErrorCode.BAD_FRAME, also counts as a decode error)."""
        with self._lock:
            self.errors[code] += 1
            if frame and code == ErrorCode.BAD_FRAME:
                self.frames_rejected += 1

    def queued(self, delta: int) -> None:
        with self._lock:
            self.turns_queued += delta

    def turn_done(self, latency_ms: Optional[float], ok: bool = True) -> None:
        """One turn answered; ``latency_ms`` None for turns kept out of the latency window."""
        with self._lock:
            if ok:
                self.turns_served += 1
            else:
                self.turns_failed += 1
            if latency_ms is not None:
                self._latency.append(latency_ms)

    def snapshot(self, engine_stats: Any = None) -> dict[str, Any]:
        """All counters as plain values (the Stats message's fields, without ``id``)."""
        engine = _as_dict(engine_stats)
        recording = self._recording() if self._recording is not None else None
        with self._lock:
            return {
                "recording": recording,
                "uptime_s": time.monotonic() - self._started,
                "frames_received": self.frames_received,
                "frames_dropped": self.frames_dropped,
                "frames_decoded": int(engine.get("frames_decoded", 0)),
                "decode_errors": int(engine.get("decode_errors", 0)) + self.frames_rejected,
                "turns_served": self.turns_served,
                "turns_failed": self.turns_failed,
                "turns_queued": self.turns_queued,
                "errors": dict(self.errors),
                "latency_ms": percentiles(list(self._latency)),
                "engine": engine,
            }


def _as_dict(obj: Any) -> dict[str, Any]:
    if obj is None:
        return {}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        data = dataclasses.asdict(obj)
    elif isinstance(obj, dict):
        data = dict(obj)
    else:
        data = {k: v for k, v in vars(obj).items() if not k.startswith("_")}
    # Keep what JSON can carry; the wire schema types `engine` as a free-form object.
    out: dict[str, Any] = {}
    for k, v in data.items():
        if isinstance(v, float) and not math.isfinite(v):
            out[k] = None  # JSON has no NaN
        elif isinstance(v, (int, float, str, bool, list, dict)) or v is None:
            out[k] = v
    return out
