"""`ugotme replay`: recorded sessions through one or more bundles, compared with what was answered
live and scored on the labelled turns; in this process or on Ray actors (``--ray``)."""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import logging
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Optional, TextIO

from ugotme import cli_args

from .recording_reader import RecordingError

if TYPE_CHECKING:
    from .replay import ReplaySummary, SessionReplay
    from .replay_report import ReplayReport
    from .replay_run import ReportOptions

log = logging.getLogger(__name__)

__all__ = ["register", "ReplayCommand", "run_replay", "print_replay"]


@dataclass(frozen=True)
class ReplayCommand:
    """What to run and where its results go (``json_out`` whole or absent; ``plot`` a PNG)."""

    report: "ReportOptions"
    json_out: Optional[Path] = None
    plot: Optional[Path] = None


def _fmt(v: Optional[float], spec: str = ".3f") -> str:
    return "-" if v is None else format(v, spec)


def print_replay(sessions: "list[SessionReplay]", summary: "ReplaySummary", out: TextIO) -> None:
    """Per human turn what changed against the recording, then the summary (one bundle)."""
    for s in sessions:
        out.write(f"session {s.path}" + (f" ({s.torn} torn lines/frames skipped)" if s.torn else "") + "\n")
        for t in s.turns:
            if t.from_robot:
                continue
            if t.error is not None:
                out.write(f"  turn {t.id}: ERROR {t.error}\n")
                continue
            mark = "CHANGED" if t.changed else "same   "
            out.write(f"  turn {t.id}: {mark} emotion {t.recorded_emotion} -> {t.replay_emotion}, "
                      f"p(top) {_fmt(t.recorded_top)} {_fmt(t.top_delta, '+.4f')}, max|dp| "
                      f"{_fmt(t.max_abs_delta, '.2e')}, expression {t.recorded_expression} -> "
                      f"{t.replay_expression}, faces {t.faces_recorded} -> {t.faces_replayed}"
                      f"{'' if t.faces_same else ' (other frames)'}"
                      f"{' (live bounded: ' + ', '.join(t.live_bounds) + ')' if t.live_bounds else ''}\n")
    d = dataclasses.asdict(summary)
    out.write("summary: " + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                                      for k, v in d.items()) + "\n")


def _document(cmd: ReplayCommand, report: "ReplayReport") -> dict:
    """The --json document: the report, each bundle's turn-by-turn comparison and summary; with one
    bundle also its ``sessions`` and ``summary`` at the top, as a one-bundle replay always wrote."""
    from .replay import summarise
    from .replay_report import report_json

    opts = cmd.report
    doc = {"recordings": [str(r) for r in opts.recordings], "bundles": [str(b) for b in opts.bundles],
           "report": report_json(report, turns=False),
           "replays": [{"bundle": f.name, "path": f.path, "sessions": [dataclasses.asdict(s) for s in r],
                        "summary": dataclasses.asdict(summarise(r))} for f, r in zip(report.bundles, report.replays)]}
    if len(opts.bundles) == 1:
        doc.update(recording=str(opts.recordings[0]), bundle=str(opts.bundles[0]),
                   sessions=doc["replays"][0]["sessions"], summary=doc["replays"][0]["summary"])
    return doc


def run_replay(cmd: ReplayCommand, out: Optional[TextIO] = None, err: Optional[TextIO] = None) -> int:
    from ugotme.runtime.errors import UGotMeError

    from .progress_bar import progress_bar_for
    from .record_cli import write_atomic
    from .replay import summarise
    from .replay_run import run_report
    from .replay_text import format_report

    out = out if out is not None else sys.stdout
    if cmd.report.ray is not None:
        from ugotme.cluster import ClusterError, require_ray

        try:
            require_ray()
        except ClusterError as exc:
            log.error("%s", exc)
            return 2
    unit = "sessions" if len(cmd.report.bundles) == 1 else "session replays"
    bar = progress_bar_for(err if err is not None else sys.stderr, unit)
    try:
        report = run_report(cmd.report, bar)
    except (RecordingError, UGotMeError, OSError) as exc:
        log.error("%s", exc)
        return 2
    finally:
        if bar is not None:
            bar.close()
    if len(cmd.report.bundles) == 1:
        print_replay(report.replays[0], summarise(report.replays[0]), out)
        out.write("\n")
    out.write(format_report(report))
    code = 0
    if cmd.json_out is not None:
        try:
            write_atomic(cmd.json_out, json.dumps(_document(cmd, report), indent=1) + "\n")
        except OSError as exc:
            log.error("cannot write --json %s: %s (the replay's figures are above)", cmd.json_out,
                      exc.strerror or exc)
            code = 2
    if cmd.plot is not None:
        from .replay_plot import write_plot

        try:
            write_plot(report, cmd.plot)
        except OSError as exc:
            log.error("cannot write --plot %s: %s", cmd.plot, exc.strerror or exc)
            code = 2
    return code


def _replay(args: argparse.Namespace) -> int:
    from .replay_run import ReportOptions
    from .replay_tasks import ReplaySettings

    if args.plot is not None and importlib.util.find_spec("matplotlib") is None:
        log.error("--plot needs matplotlib: pip install 'ugotme[bench]'")
        return 2
    settings = ReplaySettings(vision=args.vision, precision=args.precision)
    opts = ReportOptions(tuple(args.dir), tuple(args.bundle), settings, ray=args.ray, actors=args.actors,
                         max_retries=args.max_retries)
    return run_replay(ReplayCommand(opts, args.json, args.plot))


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    p = sub.add_parser("replay", help="run recorded sessions through bundles; compare, score labelled turns",
                       description="Feeds each recorded session's frames (as received, with their stamps) "
                                   "and turns into a fresh engine with the recorded options, once per "
                                   "bundle. With one bundle it prints per turn what changed (emotion, top "
                                   "probability, expression by emotion, the frames whose faces were used). "
                                   "Then one report: per bundle weighted-F1, accuracy and per-class F1 on "
                                   "the labelled turns (labels.jsonl: ugotme review / ugotme label), "
                                   "confusion matrices, agreement with the recorded answers and between "
                                   "bundles, turn latency p50/p95, and the sessions left out with why.")
    p.add_argument("dir", nargs="+", type=cli_args.existing_dir,
                   help="session folders or recording folders (serve --record DIR)")
    p.add_argument("--bundle", type=cli_args.existing_dir, required=True, action="append",
                   help="bundle folder to replay through; repeat it to compare bundles (named A, B, ...)")
    p.add_argument("--json", type=cli_args.writable_file, metavar="FILE",
                   help="also write the report and every turn's comparison here (whole or not at all)")
    p.add_argument("--plot", type=cli_args.writable_file, metavar="FILE.png",
                   help="also draw per-class F1, latency and confusion matrices (needs matplotlib: the "
                        "bench extra)")
    p.add_argument("--vision", choices=("live", "exact"), default="live",
                   help="live: the vision worker as recorded, waited for after every frame (the live "
                        "answers of a server that kept up, exactly with --record-frames all); exact: every "
                        "window frame detected whole at its turn (no real-time bounds)")
    p.add_argument("--precision", choices=("auto", "fp32", "int8"),
                   help="override the recorded precision (default: as recorded)")
    cli_args.add_ray_options(p, "the sessions", "ugotme installed on every node; the answers equal the "
                             "in-process run's. Starting Ray and its actors costs seconds: worth it for many "
                             "sessions")
    p.add_argument("--max-retries", type=cli_args.non_negative_int, default=2,
                   help="with --ray: times a session is given again after the worker replaying it died")
    p.set_defaults(func=_replay)
