"""Message handling of the native protocol (docs/PROTOCOL.md): frames from the PULL socket, and
describe / stats / utterance_start / turn_partial (answered at once) and turn / reset (queued, answered in
order) from the ROUTER.

Every request gets exactly one reply: a malformed one an ``error`` with its code, and an
unexpected failure of ours (a bug) ``internal``, logged with its traceback and counted."""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Any, Callable, Optional, Sequence

from ugotme.runtime.errors import FrameDecodeError, TurnError
from ugotme.runtime.results import TurnResult
from ugotme.text_check import scrub
from ugotme.wire import protocol as P

from .engine_api import EngineLike
from .stats import ServerStats
from .worker import TurnWorker

log = logging.getLogger(__name__)


class NativeHandler:
    """Turns wire messages into engine calls. ``info`` builds the Info reply's fields."""

    def __init__(self, engine: EngineLike, stats: ServerStats, worker: TurnWorker,
                 info: Callable[[int], P.Info], max_message_bytes: int = P.MAX_MESSAGE_BYTES) -> None:
        self._engine = engine
        self._stats = stats
        self._worker = worker
        self._info = info
        self._max = max_message_bytes

    # --- frames (receiver thread) ---------------------------------------------------------
    def on_frame(self, parts: Sequence[Any]) -> None:
        """One message from the frame socket: stored in the engine, or counted and dropped."""
        try:
            msg = P.decode(parts, self._max, accept=(P.Frame.TYPE,))
            if not isinstance(msg, P.Frame):  # decode checked the type: only a bug gets here
                raise TypeError(f"decode returned {msg.TYPE!r} on the frame port")
            self._engine.push_frame(msg.data, msg.stamp, msg.seq, msg.format, msg.width, msg.height)
        except P.MessageError as exc:
            self._stats.error(exc.code, frame=True)
            log.debug("frame dropped: %s", exc)
            return
        except FrameDecodeError as exc:
            self._stats.error(P.ERR_BAD_FRAME, frame=True)
            log.debug("frame dropped: %s", exc)
            return
        self._stats.frame(msg.frame_id, msg.seq)

    # --- requests (socket thread) ---------------------------------------------------------
    def on_request(self, parts: Sequence[bytes]) -> Optional[list[bytes]]:
        """One ROUTER message -> the full reply (envelope included) to send now, or None when the
        request was queued for the turn worker (which sends the reply itself)."""
        received = time.monotonic()
        envelope, body = P.split_envelope(parts)
        try:
            msg = P.decode(body, self._max, accept=P.REQUEST_TYPES)
        except P.MessageError as exc:
            self._stats.error(exc.code)
            log.info("malformed request (%s): %s", exc.code, exc.detail)
            return envelope + P.Error(exc.code, scrub(exc.detail), exc.request_id).to_frames()
        except Exception as exc:
            log.exception("decoding a request failed")
            self._stats.error(P.ERR_INTERNAL)
            return envelope + internal_error(exc, None)
        try:
            return self._dispatch(msg, envelope, received)
        except Exception as exc:
            log.exception("request %s failed", msg.TYPE)
            self._stats.error(P.ERR_INTERNAL)
            return envelope + internal_error(exc, getattr(msg, "id", None))

    def failure_reply(self, parts: Sequence[bytes]) -> list[bytes]:
        """The reply to a request whose handling failed outside on_request's own guard."""
        envelope, _ = P.split_envelope(parts)
        return envelope + P.Error(P.ERR_INTERNAL, "request handling failed").to_frames()

    def _dispatch(self, msg: P.Message, envelope: list[bytes], received: float) -> Optional[list[bytes]]:
        if isinstance(msg, P.Describe):
            return envelope + self._info(msg.id).to_frames()
        if isinstance(msg, P.StatsRequest):
            snap = self._stats.snapshot(self._engine.stats())
            return envelope + P.Stats(id=msg.id, **snap).to_frames()
        if isinstance(msg, P.Turn):
            fallback = P.Error(P.ERR_INTERNAL, "turn failed", msg.id).to_frames()  # a bug in the job
            self._worker.submit(envelope, lambda t0, m=msg: self._run_turn(m, t0), fallback, received)
            return None
        if isinstance(msg, P.UtteranceStart):
            # at once, on this thread: the hint must reach the worker while earlier turns infer
            # (the engine only records it)
            return self._at_once(envelope, msg.id, lambda: self._engine.begin_utterance(
                msg.stamp, person_id=msg.person_id), P.UtteranceStarted(msg.id))
        if isinstance(msg, P.TurnPartial):
            # at once, on this thread: the engine only hands it to its speculation thread
            return self._at_once(envelope, msg.id, lambda: self._engine.on_partial(msg.text, speaker=msg.speaker),
                                 P.PartialReceived(msg.id))
        if isinstance(msg, P.Reset):
            fallback = P.Error(P.ERR_INTERNAL, "reset failed", msg.id).to_frames()
            self._worker.submit(envelope, lambda t0, m=msg: self._run_reset(m), fallback, received)
            return None
        raise TypeError(f"no handler for the request type {msg.TYPE!r}")  # REQUEST_TYPES and this disagree

    # --- jobs (turn worker thread) --------------------------------------------------------
    def _at_once(self, envelope: list[bytes], msg_id: int, call: Callable[[], None],
                 ack: P.Message) -> list[bytes]:
        """Run a hint's engine call here and acknowledge it, or answer bad_field when the engine
        refuses it."""
        try:
            call()
        except TurnError as exc:
            self._stats.error(P.ERR_BAD_FIELD)
            return envelope + P.Error(P.ERR_BAD_FIELD, scrub(str(exc)), msg_id).to_frames()
        return envelope + ack.to_frames()

    def _run_turn(self, msg: P.Turn, received: float) -> list[bytes]:
        started = time.monotonic()
        duration = msg.duration
        if msg.from_robot and msg.start is None and duration is None:
            duration = 0.0  # the robot's own sentence needs no frames: an empty window
        try:
            result = self._engine.on_turn(msg.text, msg.start, msg.end, speaker=msg.speaker,
                                          from_robot=msg.from_robot, duration=duration,
                                          person_id=msg.person_id)
        except TurnError as exc:
            self._stats.error(P.ERR_BAD_TURN)
            self._stats.turn_done(None, ok=False)
            return P.Error(P.ERR_BAD_TURN, scrub(str(exc)), msg.id).to_frames()
        except Exception as exc:
            log.exception("engine failed on turn %d", msg.id)
            self._stats.error(P.ERR_INTERNAL)
            self._stats.turn_done(None, ok=False)
            return internal_error(exc, msg.id, "engine error: ")
        done = time.monotonic()
        server_ms = (done - received) * 1000.0
        self._stats.turn_done(None if msg.from_robot else server_ms)
        return reply_from_result(msg.id, result, queue_ms=(started - received) * 1000.0,
                                 server_ms=server_ms).to_frames()

    def _run_reset(self, msg: P.Reset) -> list[bytes]:
        self._engine.reset()
        return P.ResetDone(msg.id).to_frames()


def internal_error(exc: BaseException, request_id: Optional[int], prefix: str = "") -> list[bytes]:
    """The ``internal`` error reply for an unexpected exception (its text made safe to send)."""
    return P.Error(P.ERR_INTERNAL, scrub(f"{prefix}{type(exc).__name__}: {exc}"), request_id).to_frames()


def reply_from_result(turn_id: int, result: TurnResult, queue_ms: float,
                      server_ms: float) -> P.TurnReply:
    """Engine TurnResult -> wire TurnReply (timings in ms, plus the server's queue/total times)."""
    timings = {k: float(v) for k, v in dataclasses.asdict(result.timings).items()}
    timings["queue_ms"] = queue_ms
    timings["server_ms"] = server_ms
    return P.TurnReply(
        id=turn_id, engine_turn=int(result.turn_id),
        probabilities={k: float(v) for k, v in result.probabilities.items()},
        used_faces=bool(result.used_faces), face_frames=int(result.face_frames),
        frames_in_window=int(result.frames_in_window), frames_skipped=int(result.frames_skipped),
        from_robot=bool(result.from_robot), bundle_version=result.bundle_version,
        untrained_components=list(result.untrained_components), timings=timings,
        notes=[str(n) for n in result.notes], note_codes=[n.code.value for n in result.notes],
        emotion=result.emotion, expression=result.expression,
        frames_failed=int(getattr(result, "frames_failed", 0)))
