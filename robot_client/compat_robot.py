"""The robot side of the HumanoidVLE-compatible wire (what the paper's robot-side scripts do): a
PUB bound on port 5000 publishing one JPEG per single-part message, and a DEALER bound on port
2021 sending ``[task, utterance, ts_end, duration, from_ameca]`` and receiving ``[code, animation]``.
Used to test the server's compat mode and to stand in for a robot."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Optional

import zmq

from ugotme.errors import TextInputError, UGotMeError
from ugotme.text_check import check_text
from ugotme.wire.endpoints import bind_tcp
from ugotme.wire.compat import CODE_FAIL, CODE_SUCCESS, RESET_UTTERANCE

log = logging.getLogger(__name__)


class CompatTimeout(UGotMeError, TimeoutError):
    """The server sent no reply in time."""


class CompatReplyError(UGotMeError):
    """The server's reply was not ``[code, animation]`` with a known code and UTF-8 text."""


@dataclass
class CompatRobotOptions:
    host: str = "127.0.0.1"  # the robot's bind address (the server connects here)
    frame_port: int = 5000
    turn_port: int = 2021
    task: str = "vle"  # first request part; the reference server reads and ignores it
    timeout_s: float = 10.0


@dataclass(frozen=True)
class CompatReply:
    code: bytes  # b"1" success, b"2" failure
    animation: str  # "" for the robot's own sentences and the reset, "None" on failure

    @property
    def ok(self) -> bool:
        return self.code == CODE_SUCCESS


class CompatRobot:
    """Thread use: ``send_frame`` from one thread, the turn methods from one other."""

    def __init__(self, options: Optional[CompatRobotOptions] = None,
                 context: Optional[zmq.Context] = None) -> None:
        self.options = opts = options or CompatRobotOptions()
        self._own_context = context is None
        self._context = context or zmq.Context()
        self._pub = self._context.socket(zmq.PUB)
        self._dealer = self._context.socket(zmq.DEALER)
        for sock in (self._pub, self._dealer):
            sock.linger = 0
        self._pub.sndhwm = 10
        self.frame_port = bind_tcp(self._pub, opts.host, opts.frame_port)
        self.turn_port = bind_tcp(self._dealer, opts.host, opts.turn_port)
        self.frames_sent = 0
        self.frames_dropped = 0
        self.replies_corrupt = 0  # replies that were not [code, animation] (see send_raw)

    def send_frame(self, data: bytes, stamp: float = 0.0, fmt: str = "jpeg",
                   width: Optional[int] = None, height: Optional[int] = None) -> bool:
        """Publish one JPEG (stamp and size are not on this wire). PUB never blocks: with no
        subscriber or a full queue the frame is dropped; only a full queue is counted here."""
        try:
            self._pub.send(data, zmq.NOBLOCK, copy=False)
        except zmq.Again:
            self.frames_dropped += 1
            return False
        self.frames_sent += 1
        return True

    def send_turn(self, utterance: str, ts_end: float, duration: float, from_robot: bool = False,
                  timeout_s: Optional[float] = None) -> CompatReply:
        parts = [self.options.task, utterance, repr(float(ts_end)), repr(float(duration)),
                 "1" if from_robot else "0"]
        return self.send_raw([p.encode("utf-8") for p in parts], timeout_s)

    def reset(self, timeout_s: Optional[float] = None) -> CompatReply:
        return self.send_turn(RESET_UTTERANCE, time.time(), 0.0, from_robot=True, timeout_s=timeout_s)

    def send_raw(self, parts: list[bytes], timeout_s: Optional[float] = None) -> CompatReply:
        """Send any multipart request (tests use it for malformed ones) and read the reply.
        A reply that is not ``[b"1" | b"2", UTF-8 animation]`` is counted in ``replies_corrupt``,
        logged, and raised as CompatReplyError (this wire has no ids: it was the answer)."""
        wait = self.options.timeout_s if timeout_s is None else timeout_s
        if not self._dealer.poll(int(wait * 1000), zmq.POLLOUT):  # no server connected yet
            raise CompatTimeout(f"no server connected within {wait} s")
        self._dealer.send_multipart(parts, zmq.NOBLOCK)
        if not self._dealer.poll(int(wait * 1000), zmq.POLLIN):
            raise CompatTimeout(f"no reply within {wait} s")
        reply = self._dealer.recv_multipart()
        try:
            return parse_reply(reply)
        except CompatReplyError as exc:
            self.replies_corrupt += 1
            log.warning("corrupt compat reply: %s", exc)
            raise

    def close(self) -> None:
        self._pub.close(linger=0)
        self._dealer.close(linger=0)
        if self._own_context:
            self._context.term()

    def __enter__(self) -> "CompatRobot":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def parse_reply(parts: list[bytes]) -> CompatReply:
    """``[code, animation]`` -> CompatReply; CompatReplyError for anything else."""
    if len(parts) != 2:
        raise CompatReplyError(f"expected 2 parts, got {len(parts)}")
    code, raw = parts
    if code not in (CODE_SUCCESS, CODE_FAIL):
        raise CompatReplyError(f"unknown reply code {code[:16]!r}")
    try:
        animation = check_text(raw.decode("utf-8"), "animation")
    except (UnicodeDecodeError, TextInputError) as exc:
        raise CompatReplyError(f"animation is not clean UTF-8 text: {exc}") from exc
    return CompatReply(code, animation)
