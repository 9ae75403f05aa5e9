"""Replay a recorded session through a bundle and compare with what was answered live.

Each session's frames (exactly as received, with their stamps) and turns go through
``runtime.feed.feed`` (the path `ugotme infer` uses) into a fresh Engine with the recorded engine
options, except that the vision worker is off and nothing is strided: every turn's window is
processed whole at the turn, which is what the live server did when it kept up. Where the live
worker strided or bounded a turn's tail, the recorded faces (``faces_used``: frame stamps) and the
replayed ones differ and the turn says so. Expressions are variants drawn by a seeded policy, so
they are compared by the emotion they express (the exact variant is reported beside it).
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Optional

import numpy as np

from ugotme.runtime.feed import FeedItem, FrameInput, TurnInput, TurnOutcome, feed

from .recording_reader import RecordedSession, read_session, session_dirs

log = logging.getLogger(__name__)

__all__ = ["ReplayOptions", "TurnDiff", "ReplaySummary", "SessionReplay", "replay_sessions",
           "replay_engine_options", "session_items"]


@dataclass(frozen=True)
class ReplayOptions:
    """What to replay (a session folder or a recording root) through which bundle.

    precision: None keeps the recorded one. verify_hashes: check the bundle's files at start-up.
    """

    recording: Path
    bundle: Path
    precision: Optional[str] = None
    verify_hashes: bool = True


@dataclass
class TurnDiff:
    """One recorded turn against its replay (human turns carry the comparison)."""

    id: int
    text: str
    from_robot: bool
    recorded_emotion: Optional[str]
    replay_emotion: Optional[str]
    recorded_top: Optional[float]  # the recorded answer's top probability
    top_delta: Optional[float]  # replay p - recorded p of the recorded top emotion
    max_abs_delta: Optional[float]  # over the 7 probabilities
    mean_abs_delta: Optional[float]
    recorded_expression: Optional[str]
    replay_expression: Optional[str]
    expression_agrees: Optional[bool]  # the same emotion's animation (variants differ by the seed)
    faces_recorded: int
    faces_replayed: int
    faces_same: Optional[bool]  # the same frames' faces (by stamp) entered both answers
    recorded_ms: Optional[float]
    replay_ms: Optional[float]
    error: Optional[str] = None

    @property
    def changed(self) -> bool:
        return self.error is not None or self.recorded_emotion != self.replay_emotion or not self.expression_agrees


@dataclass
class SessionReplay:
    path: str
    turns: list[TurnDiff] = field(default_factory=list)
    torn: int = 0


@dataclass
class ReplaySummary:
    """Over the human turns replayed: agreement of the emotion, |delta p| (mean over turns and the 7
    labels; max) and the engine's total latency (ms)."""

    human_turns: int
    emotion_agreement: float
    expression_agreement: float
    faces_same: int
    mean_abs_delta_p: float
    max_abs_delta_p: float
    recorded_total_ms_p50: float
    replay_total_ms_p50: float
    errors: int


def replay_engine_options(meta: dict[str, Any], precision: Optional[str], verify_hashes: bool) -> Any:
    """The recorded EngineOptions with the worker off and striding off (see the module docstring)."""
    from ugotme.runtime.engine_options import EngineOptions

    known = {f.name for f in dataclasses.fields(EngineOptions)}
    recorded = {k: v for k, v in (meta.get("engine_options") or {}).items() if k in known}
    if recorded.get("policy_table") is not None:
        recorded["policy_table"] = Path(recorded["policy_table"])
    recorded.update(worker=False, vision_stride="off", verify_hashes=verify_hashes)
    if precision is not None:
        recorded["precision"] = precision
    return EngineOptions(**recorded)


def session_items(session: RecordedSession) -> Iterator[FeedItem]:
    """The session's frames and turns in the order the live engine got them (by receipt time)."""
    frames = session.frame_bytes()
    pending = next(frames, None)
    for turn in session.turns:
        while pending is not None and pending[0].received_at <= float(turn.get("received_at", 0.0)):
            meta, data = pending
            yield FrameInput(data, meta.stamp, meta.seq, meta.fmt, meta.width, meta.height)
            pending = next(frames, None)
        yield TurnInput(turn["text"], turn.get("start"), float(turn["end"]), speaker=turn.get("speaker"),
                        from_robot=bool(turn.get("from_robot")), duration=turn.get("duration"),
                        person_id=turn.get("person_id"), tag=turn)


def _family(table: dict[str, tuple[str, ...]], expression: Optional[str]) -> Optional[str]:
    for label, names in table.items():
        if expression in names:
            return label
    return None


def compare(recorded: dict[str, Any], outcome: TurnOutcome, table: dict[str, tuple[str, ...]]) -> TurnDiff:
    """One turn's differences (recorded: a turns.jsonl line)."""
    rec = recorded.get("reply") or {}
    result = outcome.result
    rec_faces = [(f["seq"], f["timestamp"]) for f in rec.get("faces_used") or []]
    new_faces = [(f.seq, f.timestamp) for f in result.faces_used] if result is not None else []
    diff = TurnDiff(id=int(recorded.get("id", 0)), text=str(recorded.get("text")),
                    from_robot=bool(recorded.get("from_robot")), recorded_emotion=rec.get("emotion"),
                    replay_emotion=result.emotion if result else None, recorded_top=None, top_delta=None,
                    max_abs_delta=None, mean_abs_delta=None, recorded_expression=rec.get("expression"),
                    replay_expression=result.expression if result else None, expression_agrees=None,
                    faces_recorded=len(rec_faces), faces_replayed=len(new_faces), faces_same=None,
                    recorded_ms=(rec.get("timings") or {}).get("total_ms"),
                    replay_ms=result.timings.total_ms if result else None, error=outcome.error)
    if result is None or diff.from_robot:
        return diff
    probs = rec.get("probabilities") or {}
    if probs and diff.recorded_emotion in probs:
        diff.recorded_top = float(probs[diff.recorded_emotion])
        diff.top_delta = float(result.probabilities.get(diff.recorded_emotion, 0.0)) - diff.recorded_top
        gaps = [abs(float(result.probabilities.get(k, 0.0)) - float(v)) for k, v in probs.items()]
        diff.max_abs_delta, diff.mean_abs_delta = max(gaps), float(np.mean(gaps))
    diff.expression_agrees = _family(table, diff.recorded_expression) == _family(table, diff.replay_expression)
    diff.faces_same = rec_faces == new_faces
    return diff


def replay_sessions(opts: ReplayOptions) -> tuple[list[SessionReplay], ReplaySummary]:
    """Replay every session of ``opts.recording`` (RecordingError when there is none)."""
    from ugotme.runtime.engine import Engine
    from ugotme.runtime.policy import DEFAULT_EXPRESSIONS, load_table

    out: list[SessionReplay] = []
    for path in session_dirs(opts.recording):
        session = read_session(path)
        replay = SessionReplay(str(path), torn=session.torn)
        by_turn: list[TurnDiff] = replay.turns
        engine_opts = replay_engine_options(session.meta, opts.precision, opts.verify_hashes)
        table = load_table(engine_opts.policy_table) if engine_opts.policy_table else DEFAULT_EXPRESSIONS
        with Engine.from_bundle(opts.bundle, engine_opts) as engine:
            def keep(outcome: TurnOutcome, table: dict[str, tuple[str, ...]] = table) -> None:
                by_turn.append(compare(outcome.turn.tag, outcome, table))

            feed(engine, session_items(session), keep)
        out.append(replay)
    return out, summarise(out)


def summarise(sessions: list[SessionReplay]) -> ReplaySummary:
    human = [t for s in sessions for t in s.turns if not t.from_robot]
    answered = [t for t in human if t.error is None]
    deltas = [t.max_abs_delta for t in answered if t.max_abs_delta is not None]
    all_deltas = [t.mean_abs_delta for t in answered if t.mean_abs_delta is not None]
    rec_ms = [t.recorded_ms for t in answered if t.recorded_ms is not None]
    new_ms = [t.replay_ms for t in answered if t.replay_ms is not None]
    n = max(len(answered), 1)
    return ReplaySummary(
        human_turns=len(human),
        emotion_agreement=sum(t.recorded_emotion == t.replay_emotion for t in answered) / n,
        expression_agreement=sum(bool(t.expression_agrees) for t in answered) / n,
        faces_same=sum(bool(t.faces_same) for t in answered),
        mean_abs_delta_p=float(np.mean(all_deltas)) if all_deltas else 0.0,
        max_abs_delta_p=float(max(deltas)) if deltas else 0.0,
        recorded_total_ms_p50=float(np.median(rec_ms)) if rec_ms else 0.0,
        replay_total_ms_p50=float(np.median(new_ms)) if new_ms else 0.0,
        errors=len(human) - len(answered))
