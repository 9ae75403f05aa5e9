"""Replay a recorded session through a bundle and compare with what was answered live.

Each session's frames (exactly as received, with their stamps) and turns go through
``runtime.feed.feed`` (the path `ugotme infer` uses) into a fresh Engine with the recorded engine
options and its utterance-start hints, in the order the live engine got them (by receipt time).
Two ways to run the vision side (``vision``):

* ``live`` (default): the worker on as recorded (its focus detection, striding and turn-end bounds)
  and waited for after every frame and hint: the live answers, exactly, for a session recorded
  with ``--record-frames all`` on a server that kept up with the camera (with ``turns`` the
  frames between windows are missing, so the worker's focus regions and speculation may differ);
* ``exact``: the worker off and nothing strided: every frame of a turn's window is detected whole
  and encoded at the turn: what the bundle answers without any real-time bound.

Every turn says whether the same frames' faces (``faces_used``, by stamp) entered both answers,
which explains most differences. Expressions are variants drawn by a seeded policy, so they are
compared by the emotion they express (the exact variant is reported beside it).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Optional

import numpy as np

from ugotme.runtime.feed import FeedItem, FrameInput, HintInput, TurnInput, TurnOutcome, feed

from .recording_reader import RecordedSession, read_session, session_dirs

log = logging.getLogger(__name__)

VISION_MODES = ("live", "exact")
BOUND_NOTES = ("tail_frames_skipped", "tail_faces_limited")  # the live turn's real-time bounds

__all__ = ["ReplayOptions", "TurnDiff", "ReplaySummary", "SessionReplay", "replay_sessions", "replay_session",
           "replay_engine_options", "session_items", "summarise", "open_engine", "EngineFactory"]


@dataclass(frozen=True)
class ReplayOptions:
    """What to replay (a session folder or a recording root) through which bundle.

    precision: None keeps the recorded one. verify_hashes: check the bundle's files at start-up.
    """

    recording: Path
    bundle: Path
    vision: str = "live"  # "live" | "exact" (the module docstring)
    precision: Optional[str] = None
    verify_hashes: bool = True

    def __post_init__(self) -> None:
        if self.vision not in VISION_MODES:
            raise ValueError(f"vision {self.vision!r} not in {VISION_MODES}")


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
    live_bounds: list[str] = field(default_factory=list)  # BOUND_NOTES the live turn hit
    box_delta_px: Optional[float] = None  # with faces_same: the largest box coordinate difference
    error: Optional[str] = None

    @property
    def changed(self) -> bool:
        return self.error is not None or self.recorded_emotion != self.replay_emotion or not self.expression_agrees


@dataclass
class SessionReplay:
    """One session replayed through one bundle: every turn against its recorded answer."""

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


def replay_engine_options(meta: dict[str, Any], vision: str, precision: Optional[str], verify_hashes: bool) -> Any:
    """The recorded EngineOptions; ``exact``: with the worker and striding off (the module docstring)."""
    from ugotme.runtime.options import EngineOptions

    known = EngineOptions.flat_names()
    recorded = {k: v for k, v in (meta.get("engine_options") or {}).items() if k in known}
    if recorded.get("policy_table") is not None:
        recorded["policy_table"] = Path(recorded["policy_table"])
    recorded["verify_hashes"] = verify_hashes
    if vision == "exact":
        recorded.update(worker=False, vision_stride="off")
    if precision is not None:
        recorded["precision"] = precision
    return EngineOptions.of(**recorded)


def session_items(session: RecordedSession) -> Iterator[FeedItem]:
    """The session's frames, hints and turns in the order the live engine got them (receipt time;
    a turn after the frames and hints received before it was asked)."""
    frames = session.frame_bytes()
    hints = sorted(session.hints, key=lambda h: float(h.get("received_at", 0.0)))
    pending = next(frames, None)
    h = 0
    for turn in session.turns:
        asked = float(turn.get("received_at", 0.0))
        while True:
            frame_at = pending[0].received_at if pending is not None else None
            hint_at = float(hints[h].get("received_at", 0.0)) if h < len(hints) else None
            if hint_at is not None and hint_at <= asked and (frame_at is None or hint_at <= frame_at):
                yield HintInput(float(hints[h]["start"]), hints[h].get("person_id"))
                h += 1
            elif pending is not None and frame_at is not None and frame_at <= asked:
                meta, data = pending
                yield FrameInput(data, meta.stamp, meta.seq, meta.fmt, meta.width, meta.height)
                pending = next(frames, None)
            else:
                break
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
                    replay_ms=result.timings.total_ms if result else None, error=outcome.error,
                    live_bounds=[c for c in rec.get("note_codes") or [] if c in BOUND_NOTES])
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
    if diff.faces_same and rec_faces:
        diff.box_delta_px = max(abs(float(a) - float(b)) for f, g in zip(rec["faces_used"], result.faces_used)
                                for a, b in zip(f["box"], g.box))
    return diff


EngineFactory = Callable[[Path, Any], Any]  # (bundle folder, EngineOptions) -> an open Engine


def open_engine(bundle: Path, options: Any) -> Any:
    """A fresh Engine on a freshly opened bundle (the default ``EngineFactory``)."""
    from ugotme.runtime.engine import Engine

    return Engine.from_bundle(bundle, options)


def replay_session(session: RecordedSession, bundle: Path, vision: str = "live", precision: Optional[str] = None,
                   verify_hashes: bool = True, engine_for: EngineFactory = open_engine) -> SessionReplay:
    """One recorded session through ``bundle``: a fresh engine with the recorded options, every turn
    compared with its recorded answer (UGotMeError when the bundle refuses the options)."""
    from ugotme.runtime.turn.policy import DEFAULT_EXPRESSIONS, load_table

    replay = SessionReplay(str(session.path), torn=session.torn)
    engine_opts = replay_engine_options(session.meta, vision, precision, verify_hashes)
    table = load_table(engine_opts.turn.policy_table) if engine_opts.turn.policy_table else DEFAULT_EXPRESSIONS
    with engine_for(Path(bundle), engine_opts) as engine:
        def keep(outcome: TurnOutcome) -> None:
            replay.turns.append(compare(outcome.turn.tag, outcome, table))

        feed(engine, session_items(session), keep, pace=vision == "live")
    return replay


def replay_sessions(opts: ReplayOptions) -> tuple[list[SessionReplay], ReplaySummary]:
    """Replay every session of ``opts.recording`` (RecordingError when there is none)."""
    out = [replay_session(read_session(path), opts.bundle, opts.vision, opts.precision, opts.verify_hashes)
           for path in session_dirs(opts.recording)]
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
