"""The robot side of the native protocol (docs/PROTOCOL.md): frames out on a PUSH socket, requests
on a DEALER socket, using the same message classes as the server (ugotme.wire.protocol).

Thread use: ``send_frame`` from the streaming thread only; every request method from one other
thread (each socket belongs to one thread).

Replies are decoded as strictly as the server decodes requests: a corrupt reply (not a valid
message, or of the wrong type) is counted in ``replies_corrupt`` and logged; when it carries the
request's id the request fails with CorruptReplyError at once, otherwise it is skipped and the
reply is still awaited. Frames keep streaming either way.
"""

from __future__ import annotations

import itertools
import logging
import time
from dataclasses import dataclass
from typing import Optional, Union

import zmq

from ugotme.errors import UGotMeError
from ugotme.wire import protocol as P
from ugotme.wire.endpoints import tcp_endpoint
from ugotme.wire.security import ClientCurve, secure_client_socket

log = logging.getLogger(__name__)


class RequestError(UGotMeError):
    """The server answered a request with an ``error`` message (``code`` from protocol.ERROR_CODES)."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code


class RequestTimeout(UGotMeError, TimeoutError):
    """No reply within the timeout (server down, restarted, or overloaded)."""


class CorruptReplyError(UGotMeError):
    """The reply to a request was not a valid message of the expected type (``code``: the
    protocol error code that decoding it gave)."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"corrupt reply ({code}): {message}")
        self.code = code


@dataclass
class LinkOptions:
    host: str = "127.0.0.1"
    frame_port: int = 5560
    turn_port: int = 5561
    frame_id: str = "left_eye_camera"
    send_hwm: int = 10  # frames queued towards the server before new ones are dropped (counted)
    curve: Optional[ClientCurve] = None
    timeout_s: float = 10.0  # per request


class NativeLink:
    """Connects to a native server. Frames are sent without blocking: when the server is away or
    behind, the frame is dropped and counted in ``frames_dropped`` (so the camera never stalls)."""

    def __init__(self, options: Optional[LinkOptions] = None,
                 context: Optional[zmq.Context] = None) -> None:
        self.options = opts = options or LinkOptions()
        self._own_context = context is None
        self._context = context or zmq.Context()
        self._push = self._context.socket(zmq.PUSH)
        self._dealer = self._context.socket(zmq.DEALER)
        for sock in (self._push, self._dealer):
            sock.linger = 0
            if opts.curve is not None:
                secure_client_socket(sock, opts.curve)
        self._push.sndhwm = opts.send_hwm
        self._push.setsockopt(zmq.IMMEDIATE, 1)  # queue only on live connections: no stale frames
        self._push.connect(tcp_endpoint(opts.host, opts.frame_port))
        self._dealer.connect(tcp_endpoint(opts.host, opts.turn_port))
        self._ids = itertools.count(1)
        self._seq = itertools.count(0)
        self.frames_sent = 0
        self.frames_dropped = 0
        self.replies_corrupt = 0  # replies that did not decode (or had the wrong type), see request

    # --- frames -----------------------------------------------------------------------------
    def send_frame(self, data: bytes, stamp: float, fmt: str = "jpeg", width: Optional[int] = None,
                   height: Optional[int] = None, seq: Optional[int] = None) -> bool:
        """Send one frame; False when it was dropped (no connection or queue full)."""
        msg = P.Frame(seq=next(self._seq) if seq is None else seq, stamp=stamp,
                      frame_id=self.options.frame_id, format=fmt, width=width, height=height, data=data)
        try:
            self._push.send_multipart(msg.to_frames(), zmq.NOBLOCK, copy=False)
        except zmq.Again:
            self.frames_dropped += 1
            return False
        self.frames_sent += 1
        return True

    # --- requests ---------------------------------------------------------------------------
    def request(self, msg: P.Message, timeout_s: Optional[float] = None) -> P.Message:
        """Send a request and wait for the reply with the same id (stale replies are skipped).
        Raises RequestError for an ``error`` reply, RequestTimeout when none comes."""
        want = getattr(msg, "id", None)
        deadline = time.monotonic() + (self.options.timeout_s if timeout_s is None else timeout_s)
        # A DEALER with no usable connection (server down, CURVE refused) blocks on send: wait
        # for it to become writable within the deadline instead.
        if not self._dealer.poll(max(1, int((deadline - time.monotonic()) * 1000)), zmq.POLLOUT):
            raise RequestTimeout(f"cannot send {msg.TYPE} {want}: no connection to the server")
        try:
            self._dealer.send_multipart(msg.to_frames(), zmq.NOBLOCK)
        except zmq.Again as exc:
            raise RequestTimeout(f"cannot send {msg.TYPE} {want}: queue full") from exc
        while True:
            left_ms = int((deadline - time.monotonic()) * 1000)
            if left_ms <= 0 or not self._dealer.poll(left_ms, zmq.POLLIN):
                raise RequestTimeout(f"no reply to {msg.TYPE} {want} within the timeout")
            parts = self._dealer.recv_multipart()
            try:
                reply = P.decode(parts)
            except P.MessageError as exc:
                self.replies_corrupt += 1
                log.warning("corrupt reply while waiting for %s %s (%s): %s", msg.TYPE, want, exc.code,
                            exc.detail)
                if exc.request_id is not None and exc.request_id == want:
                    raise CorruptReplyError(exc.code, exc.detail) from exc
                continue  # whose it was is unknown: ours may still come
            if getattr(reply, "id", None) != want:
                log.debug("skipping a stale reply %s %s", reply.TYPE, getattr(reply, "id", None))
                continue
            if isinstance(reply, P.Error):
                raise RequestError(reply.code, reply.message)
            return reply

    def _expect(self, reply: P.Message, cls: type
                ) -> "Union[P.Info, P.TurnReply, P.ResetDone, P.Stats, P.UtteranceStarted, P.PartialReceived]":
        if not isinstance(reply, cls):
            self.replies_corrupt += 1
            log.warning("corrupt reply: expected %s, got %s", cls.TYPE, reply.TYPE)
            raise CorruptReplyError(P.ERR_UNKNOWN_TYPE, f"expected {cls.TYPE!r}, got {reply.TYPE!r}")
        return reply

    def describe(self, timeout_s: Optional[float] = None) -> P.Info:
        reply = self.request(P.Describe(next(self._ids)), timeout_s)
        return self._expect(reply, P.Info)

    def turn(self, text: str, end: float, start: Optional[float] = None,
             duration: Optional[float] = None, speaker: Optional[str] = None,
             from_robot: bool = False, person_id: Optional[str] = None,
             timeout_s: Optional[float] = None) -> P.TurnReply:
        msg = P.Turn(id=next(self._ids), text=text, end=end, start=start, duration=duration,
                     speaker=speaker, from_robot=from_robot, person_id=person_id)
        return self._expect(self.request(msg, timeout_s), P.TurnReply)

    def utterance_start(self, stamp: float, speaker: Optional[str] = None,
                        person_id: Optional[str] = None,
                        timeout_s: Optional[float] = None) -> P.UtteranceStarted:
        """Tell the server a human utterance started at ``stamp`` (frame clock); answered at once."""
        msg = P.UtteranceStart(id=next(self._ids), stamp=stamp, speaker=speaker, person_id=person_id)
        return self._expect(self.request(msg, timeout_s), P.UtteranceStarted)

    def turn_partial(self, text: str, stamp: float, speaker: Optional[str] = None,
                     person_id: Optional[str] = None,
                     timeout_s: Optional[float] = None) -> P.PartialReceived:
        """Send an interim transcript (the utterance so far at ``stamp``); answered at once."""
        msg = P.TurnPartial(id=next(self._ids), text=text, stamp=stamp, speaker=speaker, person_id=person_id)
        return self._expect(self.request(msg, timeout_s), P.PartialReceived)

    def reset(self, timeout_s: Optional[float] = None) -> P.ResetDone:
        return self._expect(self.request(P.Reset(next(self._ids)), timeout_s), P.ResetDone)

    def stats(self, timeout_s: Optional[float] = None) -> P.Stats:
        return self._expect(self.request(P.StatsRequest(next(self._ids)), timeout_s), P.Stats)

    def close(self) -> None:
        self._push.close(linger=0)
        self._dealer.close(linger=0)
        if self._own_context:
            self._context.term()

    def __enter__(self) -> "NativeLink":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

