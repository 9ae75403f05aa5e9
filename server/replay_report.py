"""The figures of a many-bundle replay: per bundle (and for the recorded answers) weighted-F1,
accuracy, per-class F1 and the confusion matrix on the labelled human turns (``ugotme.metrics``,
the code `ugotme eval` uses), agreement with the recorded answers and between each pair of bundles
(the fraction of human turns answered with the same emotion), turn latency p50/p95, and the
sessions left out with why. Pure data in, data out: no engine, no I/O."""

from __future__ import annotations

import dataclasses
import enum
import logging
from dataclasses import dataclass, field
from typing import Any, Optional, Sequence

import numpy as np

from ugotme.metrics import F1Report, confusion_matrix, f1_report
from ugotme.runtime.bundle.manifest import LABELS

from .labels import SKIP
from .replay import SessionReplay, TurnDiff
from .replay_tasks import SessionFailure

log = logging.getLogger(__name__)

__all__ = ["BundleFigures", "PairAgreement", "LabelCounts", "ReplayReport", "build_report", "report_json",
           "bundle_names"]


@dataclass
class BundleFigures:
    """One bundle's (or the recorded answers') figures over the sessions it replayed."""

    name: str  # "A", "B", ... ("recorded": the live answers)
    path: str
    version: str
    sessions: int
    human_turns: int
    errors: int  # human turns the engine refused
    labelled: int  # human turns answered and labelled with an emotion
    f1: Optional[F1Report]  # None when no turn is labelled
    confusion: list[list[int]]  # LABELS order, rows gold, columns predicted
    agreement_with_recorded: Optional[float]  # fraction of answered human turns, same emotion as recorded
    compared_with_recorded: int
    latency_ms_p50: Optional[float]  # the engine's turn time (TurnResult.timings.total_ms)
    latency_ms_p95: Optional[float]


@dataclass(frozen=True)
class PairAgreement:
    """How often two bundles answered a human turn with the same emotion (turns both answered)."""

    a: str
    b: str
    agreement: Optional[float]
    turns: int


@dataclass(frozen=True)
class LabelCounts:
    """Labels over the scored sessions' human turns: emotions, skips, and names not in LABELS."""

    labelled: int = 0
    skipped: int = 0
    unknown: int = 0


@dataclass
class ReplayReport:
    """Everything ``ugotme replay`` reports for several bundles (``report_json`` renders it)."""

    bundles: list[BundleFigures]
    recorded: BundleFigures
    pairs: list[PairAgreement]
    failures: list[SessionFailure]
    labels: LabelCounts
    sessions_found: int
    retries: int = 0
    runner: str = "in-process"
    workers: int = 1
    seconds: float = 0.0
    ray_start_s: float = 0.0  # starting or joining Ray (0: in-process, or a runtime already up)
    actors_start_s: float = 0.0  # until every actor answered (imports; bundles open on first use)
    replays: list[list[SessionReplay]] = field(default_factory=list)  # per bundle, session order


def bundle_names(n: int) -> list[str]:
    """A, B, ..., Z, then B27, B28, ... (short names for tables)."""
    return [chr(ord("A") + i) if i < 26 else f"B{i + 1}" for i in range(n)]


Key = tuple[str, int]  # (session path, turn id)


def _gold(labels: dict[str, dict[int, str]], key: Key) -> Optional[str]:
    return labels.get(key[0], {}).get(key[1])


def _percentile(values: list[float], q: float) -> Optional[float]:
    return float(np.percentile(np.asarray(values, np.float64), q)) if values else None


def _f1(pairs: list[tuple[str, str]]) -> tuple[Optional[F1Report], list[list[int]]]:
    if not pairs:
        return None, np.zeros((len(LABELS), len(LABELS)), np.int64).tolist()
    gold = [LABELS.index(g) for g, _ in pairs]
    pred = [LABELS.index(p) for _, p in pairs]
    return f1_report(gold, pred, LABELS), confusion_matrix(np.array(gold), np.array(pred), len(LABELS)).tolist()


def _human(replays: Sequence[SessionReplay]) -> dict[Key, TurnDiff]:
    return {(s.path, t.id): t for s in replays for t in s.turns if not t.from_robot}


def _figures(name: str, path: str, version: str, replays: Sequence[SessionReplay],
             labels: dict[str, dict[int, str]], recorded: bool = False) -> BundleFigures:
    turns = _human(replays)
    answered = {k: t for k, t in turns.items() if t.error is None}
    emotion = {k: (t.recorded_emotion if recorded else t.replay_emotion) for k, t in answered.items()}
    scored = [(_gold(labels, k), e) for k, e in emotion.items()]
    scored = [(g, e) for g, e in scored if g in LABELS and e in LABELS]
    report, cm = _f1(scored)  # type: ignore[arg-type]
    compared = [t for t in answered.values() if t.recorded_emotion is not None]
    agree = None if recorded or not compared else sum(t.recorded_emotion == t.replay_emotion
                                                       for t in compared) / len(compared)
    ms = [t.recorded_ms if recorded else t.replay_ms for t in answered.values()]
    ms_ok = [float(m) for m in ms if m is not None]
    return BundleFigures(name, path, version, len(replays), len(turns), len(turns) - len(answered), len(scored),
                         report, cm, agree, 0 if recorded else len(compared), _percentile(ms_ok, 50),
                         _percentile(ms_ok, 95))


def _label_counts(replays: Sequence[Sequence[SessionReplay]], labels: dict[str, dict[int, str]]) -> LabelCounts:
    keys = {k for per_bundle in replays for k in _human(per_bundle)}
    found = [g for g in (_gold(labels, k) for k in keys) if g is not None]
    return LabelCounts(sum(g in LABELS for g in found), sum(g == SKIP for g in found),
                       sum(g not in LABELS and g != SKIP for g in found))


def _pairs(names: Sequence[str], replays: Sequence[Sequence[SessionReplay]]) -> list[PairAgreement]:
    answered = [{k: t.replay_emotion for k, t in _human(r).items() if t.error is None} for r in replays]
    out = []
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            both = answered[i].keys() & answered[j].keys()
            same = sum(answered[i][k] == answered[j][k] for k in both)
            out.append(PairAgreement(names[i], names[j], same / len(both) if both else None, len(both)))
    return out


def build_report(bundles: Sequence[tuple[str, str]], replays: Sequence[list[SessionReplay]],
                 labels: dict[str, dict[int, str]], failures: Sequence[SessionFailure],
                 sessions_found: int) -> ReplayReport:
    """bundles: (path, version) per bundle; replays: per bundle its sessions' replays (session order);
    labels: session path -> turn id -> label (an emotion of LABELS or SKIP, left out)."""
    names = bundle_names(len(bundles))
    figures = [_figures(n, p, v, r, labels) for n, (p, v), r in zip(names, bundles, replays)]
    # the recorded answers: every session some bundle replayed, once
    seen: dict[str, SessionReplay] = {}
    for per_bundle in replays:
        for s in per_bundle:
            seen.setdefault(s.path, s)
    recorded = _figures("recorded", "", "as recorded", list(seen.values()), labels, recorded=True)
    return ReplayReport(figures, recorded, _pairs(names, replays), list(failures), _label_counts(replays, labels),
                        sessions_found, replays=[list(r) for r in replays])


def _plain(value: Any) -> Any:
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def report_json(report: ReplayReport, turns: bool = True) -> dict[str, Any]:
    """The report as JSON-ready values (codes as their strings); ``turns``: with every turn's diff."""
    doc = _plain(dataclasses.asdict(report))
    doc["failures"] = [{**f, "failed": p.failed} for f, p in zip(doc["failures"], report.failures)]
    doc["labels_order"] = list(LABELS)
    if not turns:
        doc.pop("replays")
    return doc
