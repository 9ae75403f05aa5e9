"""The camera thread: read a frame, stamp it, JPEG-encode it at a set quality, send it, at a set
rate. It never waits for the server: the sender drops (and counts) what cannot go out now."""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Optional

import cv2
import numpy as np

from .sources import FrameSource

log = logging.getLogger(__name__)

SendFn = Callable[[np.ndarray, float, int, int], bool]  # (jpeg bytes, stamp, width, height) -> sent?


@dataclass(frozen=True)
class StreamOptions:
    fps: float = 25.0
    quality: int = 90  # JPEG quality 1..100: lower is smaller and faster, blurrier faces
    max_frames: Optional[int] = None  # stop after this many frames (None: until stopped)


@dataclass
class StreamStats:
    frames_read: int = 0
    frames_sent: int = 0
    frames_dropped: int = 0  # the sender refused them (no connection, queue full)
    frames_late: int = 0  # the schedule slipped by more than a frame (reading/encoding too slow)
    encode_ms: deque = field(default_factory=lambda: deque(maxlen=1000))  # last encode times
    bytes_sent: int = 0


class FrameStreamer:
    """Runs ``source`` -> JPEG -> ``send`` on its own thread at ``options.fps``."""

    def __init__(self, source: FrameSource, send: SendFn, options: Optional[StreamOptions] = None) -> None:
        self._source = source
        self._send = send
        self.options = options or StreamOptions()
        if not 1 <= self.options.quality <= 100 or self.options.fps <= 0:
            raise ValueError(f"bad stream options {self.options}")
        self.stats = StreamStats()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="ugotme-camera", daemon=True)
        self.started_at: Optional[float] = None  # time.time() of the first frame

    def start(self) -> "FrameStreamer":
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout)

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    def _loop(self) -> None:
        period = 1.0 / self.options.fps
        params = [cv2.IMWRITE_JPEG_QUALITY, int(self.options.quality)]
        next_t = time.monotonic()
        try:
            while not self._stop.is_set():
                if self.options.max_frames is not None and self.stats.frames_read >= self.options.max_frames:
                    return
                frame = self._source.read()
                if frame is None:
                    log.info("frame source ended after %d frames", self.stats.frames_read)
                    return
                stamp = time.time()  # acquisition time, the robot's clock
                if self.started_at is None:
                    self.started_at = stamp
                self.stats.frames_read += 1
                t0 = time.perf_counter()
                ok, jpeg = cv2.imencode(".jpg", frame, params)
                self.stats.encode_ms.append((time.perf_counter() - t0) * 1000.0)
                if not ok:
                    log.warning("JPEG encoding failed; frame skipped")
                    continue
                height, width = frame.shape[:2]
                if self._send(jpeg, stamp, width, height):
                    self.stats.frames_sent += 1
                    self.stats.bytes_sent += int(jpeg.nbytes)
                else:
                    self.stats.frames_dropped += 1
                next_t += period
                delay = next_t - time.monotonic()
                if delay > 0:
                    self._stop.wait(delay)
                elif delay < -period:
                    self.stats.frames_late += 1
                    next_t = time.monotonic()  # do not burst to catch up
        finally:
            self._source.close()
