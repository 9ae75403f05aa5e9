"""The turn worker: one thread that runs queued turn jobs in arrival order and hands each reply
back to the socket thread over an inproc PUSH socket (ZeroMQ sockets are not shared between
threads). Turns are never dropped: the queue is unbounded and drained before the worker exits."""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import zmq

from ugotme.wire.protocol import ErrorCode

from .stats import ServerStats

log = logging.getLogger(__name__)

JobFn = Callable[[float], list[bytes]]  # received time (monotonic s) -> reply body frames


@dataclass
class Job:
    envelope: list[bytes]  # ROUTER routing frames to put before the reply
    run: JobFn
    received: float  # time.monotonic() at receipt
    fallback: list[bytes]  # reply body if ``run`` fails unexpectedly (a bug): the peer still gets one


class TurnWorker:
    """Runs jobs in FIFO order on its own thread; each reply goes to ``reply_endpoint``."""

    def __init__(self, context: zmq.Context, reply_endpoint: str, stats: ServerStats,
                 poll_s: float = 0.1) -> None:
        self._context = context
        self._endpoint = reply_endpoint
        self._stats = stats
        self._poll_s = poll_s
        self._queue: "queue.Queue[Job]" = queue.Queue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="ugotme-turn-worker", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def submit(self, envelope: Sequence[bytes], run: JobFn, fallback: Sequence[bytes],
               received: Optional[float] = None) -> None:
        self._stats.queued(+1)
        self._queue.put(Job(list(envelope), run, time.monotonic() if received is None else received,
                            list(fallback)))

    def stop(self, timeout: float = 10.0) -> None:
        """Finish the jobs already queued (bounded by ``timeout``), then exit."""
        self._stop.set()
        self._thread.join(timeout)
        if self._thread.is_alive():
            log.warning("turn worker still busy after %.1f s; leaving it (daemon thread)", timeout)

    def _loop(self) -> None:
        out = self._context.socket(zmq.PUSH)
        out.linger = 0
        out.connect(self._endpoint)
        try:
            while True:
                try:
                    job = self._queue.get(timeout=self._poll_s)
                except queue.Empty:
                    if self._stop.is_set():
                        return
                    continue
                self._stats.queued(-1)
                try:
                    body = job.run(job.received)  # jobs turn expected errors into error replies
                except Exception:
                    log.exception("turn job failed unexpectedly; answering with the fallback reply")
                    self._stats.error(ErrorCode.INTERNAL)
                    body = job.fallback
                out.send_multipart(job.envelope + body)
        finally:
            out.close(linger=0)
