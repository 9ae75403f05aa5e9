"""The server beside the robot: sockets, threads and lifecycle around one Engine.

Threads (each socket is used by one thread only):
  frames   PULL (native, bound) or SUB with conflate (compat, connected to the robot's PUB); only
           decodes the header and calls ``engine.push_frame``: it never waits on inference.
  router   ROUTER (native, bound; compat, connected to the robot's DEALER) plus an inproc PULL for
           replies; answers describe/stats at once and queues turns and resets.
  worker   runs queued turns and resets in arrival order (``worker.TurnWorker``).
All loops poll with a timeout, so ``stop()`` returns promptly; sockets close with linger 0.
"""

from __future__ import annotations

import itertools
import logging
import signal
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import zmq

from ugotme import __version__
from ugotme.frame_formats import FRAME_FORMATS
from ugotme.runtime.bundle.manifest import LABELS
from ugotme.wire import protocol as P
from ugotme.wire.security import SecurityError, ServerCurve, start_authenticator

from .answer_source import engine_answer_source
from .compat import CLOCKS
from .engine_api import EngineLike
from .modes import MODES, Mode
from .observers import ObservedEngine, Observer
from .stats import ServerStats
from .worker import TurnWorker

log = logging.getLogger(__name__)

COMPAT_CHOICES: tuple[str, ...] = ("humanoidvle",)
DEFAULT_FRAME_PORT = 5560
DEFAULT_TURN_PORT = 5561
COMPAT_FRAME_PORT = 5000
COMPAT_TURN_PORT = 2021
_DRAIN = 64  # messages handled per poll wake-up before polling again
_ids = itertools.count()


@dataclass
class ServerOptions:
    """Where to listen (native) or whom to connect to (compat), and the limits.

    frame_hwm: ZeroMQ receive high-water mark of the native frame socket, in messages. The
      receiver only copies bytes into the ring buffer, so it keeps up; if it ever does not, the
      robot's PUSH stops sending and drops (counted there; here as sequence gaps).
    port 0 picks a free port (see Server.frame_port / Server.turn_port).
    """

    host: str = "127.0.0.1"
    frame_port: int = DEFAULT_FRAME_PORT
    turn_port: int = DEFAULT_TURN_PORT
    compat: Optional[str] = None  # None (native) | "humanoidvle"
    robot_host: str = "127.0.0.1"
    robot_frame_port: int = COMPAT_FRAME_PORT
    robot_turn_port: int = COMPAT_TURN_PORT
    compat_clock: str = "arrival"  # "arrival" | "robot": see CompatHandler
    curve_dir: Optional[Path] = None
    insecure: bool = False
    frame_hwm: int = 50
    max_message_bytes: int = P.MAX_MESSAGE_BYTES
    poll_ms: int = 100


class Server:
    """Serve one engine. ``start()`` binds/connects and starts the threads; ``stop()`` ends them.

    The caller owns the engine (and closes it after ``stop()``); the server owns the observers it
    is given (``observers.Observer``: the recorder, the operator view) and closes them in ``stop()``.
    """

    def __init__(self, engine: EngineLike, options: Optional[ServerOptions] = None,
                 observers: Sequence[Observer] = (), recording: Optional[Callable[[], dict]] = None) -> None:
        """recording: the recorder's counters (``SessionRecorder.stats``), reported in
        stats_result.recording."""
        self._observed = ObservedEngine(engine, observers) if observers else None
        self.engine: EngineLike = self._observed or engine
        self.options = options or ServerOptions()
        if self.options.compat is not None and self.options.compat not in COMPAT_CHOICES:
            raise ValueError(f"compat {self.options.compat!r} not in {COMPAT_CHOICES}")
        if self.options.compat_clock not in CLOCKS:
            raise ValueError(f"compat_clock {self.options.compat_clock!r} not in {CLOCKS}")
        self._mode: Mode = MODES[self.options.compat]
        self.stats = ServerStats()
        if recording is not None:
            self.stats.report_recording(recording)
        self.frame_port: Optional[int] = None
        self.turn_port: Optional[int] = None
        self._context: Optional[zmq.Context] = None
        self._auth: Any = None
        self._curve: Optional[ServerCurve] = None
        self._stopping = threading.Event()
        self._router_stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._worker: Optional[TurnWorker] = None
        self._started = False
        self._used = False

    @property
    def mode(self) -> str:
        return self._mode.name

    # --- lifecycle --------------------------------------------------------------------------
    def start(self) -> "Server":
        if self._used:
            raise RuntimeError("server already started (a Server starts once; make a new one)")
        self._used = True
        opts = self.options
        self._curve = self._mode.curve(opts)
        ctx = self._context = zmq.Context()
        try:
            if self._curve is not None:
                self._auth = start_authenticator(ctx, self._curve)
            sockets = self._mode.open(ctx, opts, self._curve)
            self.frame_port, self.turn_port = sockets.frame_port, sockets.turn_port
            reply_endpoint = f"inproc://ugotme-replies-{next(_ids)}"
            replies = ctx.socket(zmq.PULL)
            replies.linger = 0
            replies.bind(reply_endpoint)
        except (zmq.ZMQError, SecurityError):
            self._teardown()
            raise
        self._worker = TurnWorker(ctx, reply_endpoint, self.stats, poll_s=opts.poll_ms / 1000.0)
        handler = self._mode.handler(self.engine, self.stats, self._worker, self.info, opts)
        self._threads = [
            threading.Thread(target=self._frame_loop, args=(sockets.frames, handler.on_frame),
                             name="ugotme-frames", daemon=True),
            threading.Thread(target=self._router_loop,
                             args=(sockets.router, replies, handler.on_request, handler.failure_reply),
                             name="ugotme-router", daemon=True)]
        self._worker.start()
        for t in self._threads:
            t.start()
        self._started = True
        self._log_start(sockets.where)
        return self

    def _log_start(self, where: str) -> None:
        log.info("serving bundle %s (%s mode; %s; %s)", self.engine.bundle_version, self.mode, where,
                 "CURVE" if self._curve else "no CURVE")
        fallbacks = list(self.engine.int8_fallbacks)
        if fallbacks:
            log.warning("int8 graphs failed their self-check on this CPU, serving fp32 instead: %s "
                        "(`ugotme check BUNDLE` shows the figures)", ", ".join(fallbacks))
        source = engine_answer_source(self.engine)
        sentence = source.sentence()
        if sentence:  # every reply lists the untrained components; `used_faces` says if faces answered
            (log.info if source.meaningful else log.warning)("bundle: %s", sentence)

    def stop(self, timeout: float = 10.0) -> None:
        """Stop receiving, answer the turns already queued (within ``timeout``), close everything."""
        if not self._started:
            return
        self._started = False
        self._stopping.set()
        if self._worker is not None:
            self._worker.stop(timeout)
        self._router_stop.set()
        for t in self._threads:
            t.join(timeout)
            if t.is_alive():
                log.warning("thread %s did not stop within %.1f s", t.name, timeout)
        self._teardown()
        if self._observed is not None:
            self._observed.close()
        log.info("server stopped")

    def _teardown(self) -> None:
        if self._auth is not None:
            self._auth.stop()
            self._auth = None
        if self._context is not None:
            self._context.destroy(linger=0)  # closes any socket left open, then terminates
            self._context = None

    def __enter__(self) -> "Server":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def alive(self) -> bool:
        return self._started and all(t.is_alive() for t in self._threads)

    # --- replies built here ------------------------------------------------------------------
    def info(self, request_id: int = 0) -> P.Info:
        return P.Info(id=request_id, protocol_version=P.PROTOCOL_VERSION, server=f"ugotme {__version__}",
                      mode=self.mode, bundle_version=self.engine.bundle_version, labels=list(LABELS),
                      untrained_components=list(self.engine.untrained_components),
                      frame_formats=list(FRAME_FORMATS), max_message_bytes=self.options.max_message_bytes,
                      secure=self._curve is not None, int8_fallbacks=list(self.engine.int8_fallbacks))

    def snapshot(self) -> dict[str, Any]:
        """The Stats fields (without id), e.g. for an in-process caller in compat mode."""
        return self.stats.snapshot(self.engine.stats())

    # --- thread loops ------------------------------------------------------------------------
    def _frame_loop(self, sock: zmq.Socket, on_frame: Callable[[Any], None]) -> None:
        poller = zmq.Poller()
        poller.register(sock, zmq.POLLIN)
        try:
            while not self._stopping.is_set():
                if not poller.poll(self.options.poll_ms):
                    continue
                for _ in range(_DRAIN):
                    try:
                        parts = sock.recv_multipart(zmq.NOBLOCK, copy=False)
                    except zmq.Again:
                        break
                    try:
                        on_frame(parts)
                    except Exception:
                        log.exception("frame handling failed")
                        self.stats.error(P.ERR_INTERNAL, frame=True)
        finally:
            sock.close(linger=0)

    def _router_loop(self, router: zmq.Socket, replies: zmq.Socket,
                     on_request: Callable[[list[bytes]], Optional[list[bytes]]],
                     failure_reply: Callable[[list[bytes]], list[bytes]]) -> None:
        poller = zmq.Poller()
        poller.register(router, zmq.POLLIN)
        poller.register(replies, zmq.POLLIN)
        reading = True
        try:
            while not self._router_stop.is_set():
                if reading and self._stopping.is_set():
                    poller.unregister(router)  # stopping: no new requests, only the last replies
                    reading = False
                events = dict(poller.poll(self.options.poll_ms))
                if replies in events:
                    self._forward(replies, router)
                if reading and router in events:
                    for _ in range(_DRAIN):
                        try:
                            parts = router.recv_multipart(zmq.NOBLOCK)
                        except zmq.Again:
                            break
                        try:
                            reply = on_request(parts)
                        except Exception:
                            log.exception("request handling failed")
                            self.stats.error(P.ERR_INTERNAL)
                            reply = _failure(failure_reply, parts)
                        if reply is not None:
                            self._send(router, reply)
            self._forward(replies, router)  # replies of the last turns answered before stop
        finally:
            router.close(linger=0)
            replies.close(linger=0)

    def _forward(self, replies: zmq.Socket, router: zmq.Socket) -> None:
        while True:
            try:
                parts = replies.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return
            self._send(router, parts)

    def _send(self, router: zmq.Socket, parts: list[bytes]) -> None:
        try:
            router.send_multipart(parts, zmq.NOBLOCK)
        except zmq.Again:
            self.stats.error("reply_dropped_peer_busy")
            log.warning("reply dropped: the peer's queue is full")
        except zmq.ZMQError as exc:  # EHOSTUNREACH: the peer went away before its reply
            self.stats.error("reply_unroutable")
            log.info("reply not delivered: %s", exc)


def _failure(failure_reply: Callable[[list[bytes]], list[bytes]],
             parts: list[bytes]) -> Optional[list[bytes]]:
    """The handler's failure reply to ``parts``; None (logged) if even that cannot be built."""
    try:
        return failure_reply(parts)
    except Exception:
        log.exception("no failure reply could be built; the request goes unanswered")
        return None


def run_until_signal(server: Server, poll_s: float = 0.5,
                     stop_event: Optional[threading.Event] = None) -> int:
    """Block until SIGINT/SIGTERM (or ``stop_event``), then stop the server. Returns an exit code
    (1 if a server thread died unexpectedly). Call from the main thread."""
    stop = stop_event or threading.Event()
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, lambda *_: stop.set())
    code = 0
    try:
        while not stop.wait(poll_s):
            if not server.alive():
                log.error("a server thread died; shutting down")
                code = 1
                break
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        server.stop()
    return code
