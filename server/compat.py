"""HumanoidVLE-compatible mode: the wire behaviour of the paper's robot-side scripts, so a robot
that runs them talks to this server unchanged (docs/PROTOCOL.md, "Compat mode").

The robot binds a PUB (JPEG frames, one single-part message each, no header, no timestamp) and a
DEALER; we connect a SUB (conflate) and a ROUTER. A request arrives at the ROUTER as
``[identity, task, utterance, ts_end, duration, from_ameca]`` (all UTF-8). ``task`` is read and
ignored, as the reference server does. Replies are ``[identity, b"1", animation]`` or
``[identity, b"2", b"None"]``; the robot's own sentences and the reset sentence are answered
``[identity, b"1", b""]`` (the reference computed a "keep silent" code b"0" but always sent b"1").
"""

from __future__ import annotations

import logging
import time
from typing import Any, Optional, Sequence

from ugotme.frame_formats import FORMAT_JPEG
from ugotme.runtime.errors import FrameDecodeError, TurnError
from ugotme.wire import protocol as P
from ugotme.wire.compat import CODE_SUCCESS, FAIL_REPLY, RESET_UTTERANCE, SILENT_REPLY, CompatRequest, parse_request

from .engine_api import EngineLike
from .stats import ServerStats
from .worker import TurnWorker

log = logging.getLogger(__name__)

COMPAT_STREAM = "humanoidvle"  # frame_id under which compat frames are counted
CLOCKS = ("arrival", "robot")


class CompatHandler:
    """Frames and requests of the compat mode.

    clock: "arrival" (default) takes the turn's end as the time its request reached the server,
    the clock frames are stamped with here (the reference ignored ts_end and took the newest
    frames); "robot" trusts ts_end, for robots whose clock is synchronised with the server's.
    """

    def __init__(self, engine: EngineLike, stats: ServerStats, worker: TurnWorker,
                 clock: str = "arrival", max_message_bytes: int = P.MAX_MESSAGE_BYTES) -> None:
        if clock not in CLOCKS:
            raise ValueError(f"compat clock {clock!r} not in {CLOCKS}")
        self._engine = engine
        self._stats = stats
        self._worker = worker
        self._clock = clock
        self._max = max_message_bytes
        self._seq = 0
        # Robot sentence pieces not yet in the context (worker thread only): the reference joins
        # them into one robot turn when the human answers.
        self._pending: list[tuple[str, float]] = []

    # --- frames (receiver thread) ---------------------------------------------------------
    def on_frame(self, parts: Sequence[Any]) -> None:
        stamp = time.time()  # the robot sends no timestamp: receive time on the server's clock
        if len(parts) != 1:
            self._stats.error(P.ERR_BAD_PARTS, frame=True)
            return
        data = getattr(parts[0], "buffer", parts[0])
        if memoryview(data).nbytes > self._max:
            self._stats.error(P.ERR_OVERSIZED, frame=True)
            return
        try:
            self._engine.push_frame(data, stamp, self._seq, FORMAT_JPEG)
        except FrameDecodeError:
            self._stats.error(P.ERR_BAD_FRAME, frame=True)
            return
        self._seq += 1
        self._stats.frame(COMPAT_STREAM, None)  # no sequence numbers on this wire: drops unknown

    # --- requests (socket thread) ---------------------------------------------------------
    def on_request(self, parts: Sequence[bytes]) -> Optional[list[bytes]]:
        received, arrival = time.monotonic(), time.time()
        identity, body = list(parts[:1]), list(parts[1:])
        try:
            req = parse_request(body, arrival)
        except P.MessageError as exc:
            self._stats.error(exc.code)
            log.info("malformed compat request (%s): %s", exc.code, exc.detail)
            return identity + FAIL_REPLY
        self._worker.submit(identity, lambda t0, r=req: self._run(r, t0), FAIL_REPLY, received)
        return None

    def failure_reply(self, parts: Sequence[bytes]) -> list[bytes]:
        """The reply to a request whose handling failed outside on_request's own guard."""
        return list(parts[:1]) + FAIL_REPLY

    # --- jobs (turn worker thread) --------------------------------------------------------
    def _run(self, req: CompatRequest, received: float) -> list[bytes]:
        if req.utterance.strip() == RESET_UTTERANCE:
            self._pending.clear()  # the reference kept them across the reset; a new dialogue should not
            self._engine.reset()
            log.info("compat: new dialogue")
            return SILENT_REPLY
        end = req.arrival if self._clock == "arrival" else req.ts_end
        if req.from_robot:
            if not req.utterance.strip():  # refused now: kept, it would fail the next human turn
                log.info("compat: empty robot sentence refused")
                self._stats.error(P.ERR_BAD_TURN)
                return FAIL_REPLY
            self._pending.append((req.utterance, end))
            return SILENT_REPLY
        # The robot's pieces become one robot turn now, whatever happens next: taken first, so no
        # failure can leave them behind, and a failure of theirs is not the human turn's.
        pending, self._pending = self._pending, []
        if pending:
            self._robot_turn(" ".join(t for t, _ in pending), pending[-1][1])
        try:
            result = self._engine.on_turn(req.utterance, None, end, duration=req.duration)
        except TurnError as exc:
            log.info("compat turn refused: %s", exc)
            self._stats.error(P.ERR_BAD_TURN)
            self._stats.turn_done(None, ok=False)
            return FAIL_REPLY
        except Exception:
            log.exception("engine failed on a compat turn")
            self._stats.error(P.ERR_INTERNAL)
            self._stats.turn_done(None, ok=False)
            return FAIL_REPLY
        self._stats.turn_done((time.monotonic() - received) * 1000.0)
        log.info("compat turn: %s -> %s (%.0f ms)", result.emotion, result.expression,
                 result.timings.total_ms)
        animation = result.expression if result.expression is not None else "None"
        return [CODE_SUCCESS, animation.encode("utf-8")]

    def _robot_turn(self, text: str, end: float) -> None:
        """The robot's joined sentence into the context. Refused (the engine's prompt may need a
        speaker name this wire does not carry) or failing, it is dropped, counted and logged; the
        human turn that follows is answered without it."""
        try:
            self._engine.on_turn(text, None, end, from_robot=True, duration=0.0)
        except TurnError as exc:
            log.warning("compat: the robot's sentence was refused (%s); answering the human turn "
                        "without it", exc)
            self._stats.error(P.ERR_BAD_TURN)
        except Exception:
            log.exception("engine failed on the robot's sentence")
            self._stats.error(P.ERR_INTERNAL)
