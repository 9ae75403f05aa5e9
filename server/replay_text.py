"""The printed form of a ``ReplayReport``: bundles, the paper's F1 table per bundle (the layout
`ugotme eval` prints), a summary table, agreement between bundles, confusion matrices, and the
sessions left out with their codes."""

from __future__ import annotations

import logging
from typing import Optional

from ugotme.metrics import format_table
from ugotme.runtime.bundle.manifest import LABELS

from .replay_report import BundleFigures, ReplayReport

log = logging.getLogger(__name__)

__all__ = ["format_report"]


def _num(v: Optional[float], spec: str) -> str:
    return "-" if v is None else format(v, spec)


def _summary_row(f: BundleFigures) -> list[str]:
    return [f.name, str(f.sessions), str(f.human_turns), str(f.errors), str(f.labelled),
            _num(f.f1.weighted_f1 if f.f1 else None, ".2f"), _num(f.f1.accuracy if f.f1 else None, ".2f"),
            _num(f.agreement_with_recorded, ".3f"), _num(f.latency_ms_p50, ".1f"), _num(f.latency_ms_p95, ".1f")]


def _table(rows: list[list[str]]) -> list[str]:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
            for r in rows]


def _confusion(f: BundleFigures) -> list[str]:
    short = [lab[:3] for lab in LABELS]
    rows = [["gold \\ predicted", *short]] + [[lab, *map(str, row)] for lab, row in zip(LABELS, f.confusion)]
    return [f"{f.name} ({f.labelled} labelled turns):", *("  " + line for line in _table(rows))]


def format_report(report: ReplayReport) -> str:
    """The report as text (ends with a newline)."""
    out = ["bundles:"]
    out += [f"  {f.name}  {f.version}  {f.path}" for f in report.bundles]
    lab = report.labels
    scored = len({s.path for per_bundle in report.replays for s in per_bundle})
    out.append(f"sessions: {scored} replayed of {report.sessions_found} found; labelled human turns: "
               f"{lab.labelled} (skipped {lab.skipped}, unknown labels {lab.unknown})")
    out.append("")
    for f in [*report.bundles, report.recorded]:
        title = f"{f.name}: {f.version}" if f.path else "recorded answers (live)"
        if f.f1 is None:
            out += [title, "  no labelled turns: no F1", ""]
        else:
            out += [format_table(f.f1, title), ""]
    rows = [["bundle", "sessions", "human", "errors", "labelled", "w-F1", "acc", "agree-rec", "p50 ms", "p95 ms"]]
    rows += [_summary_row(f) for f in [*report.bundles, report.recorded]]
    out += _table(rows)
    if report.pairs:
        out += ["", "agreement between bundles (fraction of human turns both answered with one emotion):"]
        out += [f"  {p.a}-{p.b}  {_num(p.agreement, '.3f')} ({p.turns} turns)" for p in report.pairs]
    if any(f.labelled for f in report.bundles):
        out += ["", "confusion matrices (rows: label, columns: answer):"]
        for f in [*report.bundles, report.recorded]:
            if f.labelled:
                out += _confusion(f)
    failed = [f for f in report.failures if f.failed]
    notes = [f for f in report.failures if not f.failed]
    names = [b.name for b in report.bundles]
    for title, items in (("sessions left out", failed), ("notes", notes)):
        if items:
            out += ["", f"{title}:"]
            for f in items:
                who = "" if f.bundle is None else f" (bundle {names[f.bundle]})"
                out.append(f"  {f.problem.value}{who}: {f.path}" + (f": {f.detail}" if f.detail else ""))
    start = (f" (Ray up in {report.ray_start_s:.1f} s, actors in {report.actors_start_s:.1f} s)"
             if report.runner != "in-process" else "")
    out += ["", f"ran {report.runner}{start}, {report.workers} worker(s), {report.retries} retr"
                f"{'y' if report.retries == 1 else 'ies'}, {report.seconds:.1f} s"]
    return "\n".join(out) + "\n"
