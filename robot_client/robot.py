"""The robot client: stream the camera, play the turns of a script (or stdin) against the server,
hand each answer to the expression executor, and report what happened."""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Iterator, Optional, Sequence, Union

import numpy as np

from ugotme.errors import UGotMeError
from ugotme.wire import protocol as P

from .compat_robot import CompatReply, CompatRobot
from .executor import ExpressionExecutor, HeadTurner, LoggingExecutor
from .link import NativeLink
from .script import ScriptTurn
from .sources import FrameSource
from .streamer import FrameStreamer, StreamOptions

log = logging.getLogger(__name__)

Link = Union[NativeLink, CompatRobot]


@dataclass
class TurnOutcome:
    """One scripted turn and what came back. ``round_trip_ms``: send to reply, on the robot."""

    turn: ScriptTurn
    round_trip_ms: float
    reply: Optional[P.Message] = None  # native: TurnReply or ResetDone
    compat: Optional[CompatReply] = None
    error: Optional[str] = None

    @property
    def expression(self) -> Optional[str]:
        if isinstance(self.reply, P.TurnReply):
            return self.reply.expression
        if self.compat is not None and self.compat.ok and self.compat.animation:
            return self.compat.animation
        return None


@dataclass
class RobotReport:
    outcomes: list[TurnOutcome] = field(default_factory=list)
    frames_sent: int = 0
    frames_dropped: int = 0
    frames_late: int = 0
    replies_corrupt: int = 0  # server replies that did not decode (counted and logged by the link)
    encode_ms_p50: float = 0.0
    seconds: float = 0.0


class RobotClient:
    """Owns the camera thread; ``run`` plays turns on the calling thread."""

    def __init__(self, link: Link, source: FrameSource, stream: Optional[StreamOptions] = None,
                 executor: Optional[ExpressionExecutor] = None, head: Optional[HeadTurner] = None,
                 timeout_s: float = 10.0, utterance_hints: bool = True) -> None:
        """utterance_hints: (native link) send ``utterance_start`` at each human turn's start,
        as the robot's VAD would, so the server streams the utterance's face encodings."""
        self.link = link
        self.utterance_hints = utterance_hints
        self.executor = executor or LoggingExecutor()
        self.head = head
        self.timeout_s = timeout_s
        self.streamer = FrameStreamer(source, self._send, stream)

    def _send(self, jpeg: np.ndarray, stamp: float, width: int, height: int) -> bool:
        return self.link.send_frame(jpeg, stamp, "jpeg", width, height)

    def run(self, turns: Iterable[ScriptTurn], on_outcome: Optional[Callable[[TurnOutcome], None]] = None,
            warmup_s: float = 0.0, tail_s: float = 0.0, until: Optional[threading.Event] = None) -> RobotReport:
        """Stream frames and play ``turns`` at their times (seconds after streaming starts), then go
        on streaming for ``tail_s`` (or until ``until`` is set, if sooner)."""
        report = RobotReport()
        start = time.time()
        self.streamer.start()
        try:
            began: dict[int, float] = {}  # id(turn) -> the stamp of its delivered utterance_start
            hints = self.utterance_hints and isinstance(self.link, NativeLink)
            for at, kind, turn in _schedule(turns, hints):
                _sleep_until(start + warmup_s + at)
                if kind == "hint":
                    stamp = start + warmup_s + turn.start  # on the frames' clock (time.time())
                    if self.hint(stamp):
                        began[id(turn)] = stamp
                    continue
                outcome = self.play(turn, began=began.pop(id(turn), None))
                report.outcomes.append(outcome)
                if on_outcome is not None:
                    on_outcome(outcome)
            if until is not None:
                until.wait(tail_s)
            else:
                _sleep_until(time.time() + tail_s)
        finally:
            self.streamer.stop()
        stats = self.streamer.stats
        report.frames_sent, report.frames_dropped = stats.frames_sent, stats.frames_dropped
        report.frames_late = stats.frames_late
        report.replies_corrupt = self.link.replies_corrupt
        report.encode_ms_p50 = float(np.median(list(stats.encode_ms))) if stats.encode_ms else 0.0
        report.seconds = time.time() - start
        return report

    def hint(self, stamp: float, speaker: Optional[str] = None) -> bool:
        """Send the utterance-start hint (native link); False when it could not be delivered
        (the turn still carries its own start, so nothing else depends on it)."""
        if not isinstance(self.link, NativeLink):
            return False
        try:
            self.link.utterance_start(stamp, speaker=speaker, timeout_s=self.timeout_s)
        except UGotMeError as exc:
            log.warning("utterance_start at %.3f failed: %s", stamp, exc)
            return False
        return True

    def play(self, turn: ScriptTurn, began: Optional[float] = None) -> TurnOutcome:
        """Send one turn now (its end is now) and execute the answer. ``began``: the stamp of its
        utterance_start hint, used as the turn's start (else end - duration)."""
        if self.head is not None and turn.direction_deg is not None:
            self.head.on_sound_direction(turn.direction_deg)
        end = time.time()
        t0 = time.perf_counter()
        outcome = TurnOutcome(turn, 0.0)
        try:
            if turn.partial:
                if isinstance(self.link, NativeLink):
                    outcome.reply = self.link.turn_partial(turn.text, end, speaker=turn.speaker,
                                                           timeout_s=self.timeout_s)
                # the compat protocol has no partials: nothing to send
            elif isinstance(self.link, NativeLink):
                if turn.reset:
                    outcome.reply = self.link.reset(self.timeout_s)
                else:
                    outcome.reply = self.link.turn(turn.text, end,
                                                   start=began if began is not None else end - turn.duration,
                                                   speaker=turn.speaker, from_robot=turn.robot,
                                                   timeout_s=self.timeout_s)
            elif turn.reset:
                outcome.compat = self.link.reset(self.timeout_s)
            else:
                outcome.compat = self.link.send_turn(turn.text, end, turn.duration, turn.robot,
                                                     self.timeout_s)
        except UGotMeError as exc:  # ProtocolError, RequestError, corrupt replies, timeouts
            outcome.error = str(exc)
            log.warning("turn at %.1f s failed: %s", turn.at, exc)
        outcome.round_trip_ms = (time.perf_counter() - t0) * 1000.0
        expression = outcome.expression
        if expression:
            emotion = outcome.reply.emotion if isinstance(outcome.reply, P.TurnReply) else None
            self.executor.execute(expression, emotion)
        return outcome


def _schedule(turns: Iterable[ScriptTurn], hints: bool) -> Iterator[tuple[float, str, ScriptTurn]]:
    """(seconds after streaming starts, "hint" | "play", turn) in time order. A human turn's hint
    is due at its start, but never before the previous turn was played (the server's implicit
    hint at that turn's end would replace it); a script read ahead (a Sequence) has its hints
    placed before the partials that follow them, stdin (no look-ahead) right before each turn."""
    if not hints or not isinstance(turns, Sequence):
        for turn in turns:
            if hints and turn.human:
                yield turn.start, "hint", turn
            yield turn.at, "play", turn
        return
    events: list[tuple[float, int, str, ScriptTurn]] = []
    last_final = 0.0
    for turn in sorted(turns, key=lambda t: t.at):
        if turn.human:
            events.append((max(turn.start, last_final), 0, "hint", turn))
        events.append((turn.at, 1, "play", turn))
        if not turn.partial:
            last_final = turn.at
    for at, _, kind, turn in sorted(events, key=lambda e: (e[0], e[1])):
        yield at, kind, turn


def _sleep_until(t: float) -> None:
    delay = t - time.time()
    if delay > 0:
        time.sleep(delay)
