"""How fast `ugotme replay` gets through many sessions: sessions a minute and turns a second in
this process, on a local Ray runtime with 1 and with 2 actors, and what starting Ray and its
actors costs. Prints a table and writes JSON (machine, versions, rows).

    python -m ugotme.bench.replay_scale RECORDING... --bundle B [--bundle B2] [--json F] [--actors 1 2]

Run it on a quiet machine: every mode replays every session through every bundle once.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import importlib.util
import json
import logging
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional, Sequence

log = logging.getLogger(__name__)

__all__ = ["ScaleRow", "measure", "format_rows", "main"]


@dataclass(frozen=True)
class ScaleRow:
    """One way of running the replay and how fast it went (wall time includes Ray's start-up)."""

    mode: str  # "in-process" | "ray auto, N actors"
    actors: int
    tasks: int  # sessions x bundles
    turns: int
    wall_s: float
    sessions_per_min: float
    turns_per_s: float
    ray_start_s: float
    actors_start_s: float


def _row(mode: str, report) -> ScaleRow:
    tasks = sum(len(r) for r in report.replays)
    turns = sum(len(s.turns) for r in report.replays for s in r)
    wall = max(report.seconds, 1e-9)
    return ScaleRow(mode, report.workers, tasks, turns, round(wall, 2), round(60.0 * tasks / wall, 2),
                    round(turns / wall, 2), round(report.ray_start_s, 2), round(report.actors_start_s, 2))


def measure(recordings: Sequence[Path], bundles: Sequence[Path], actors: Sequence[int] = (1, 2),
            ray: bool = True) -> list[ScaleRow]:
    """Replay everything in process, then on a fresh local Ray runtime per actor count."""
    from ugotme.server.replay_run import ReportOptions, run_report

    base = ReportOptions(tuple(recordings), tuple(bundles))
    rows = [_row("in-process", run_report(base))]
    if ray:
        for n in actors:
            report = run_report(ReportOptions(base.recordings, base.bundles, ray="auto", actors=n))
            rows.append(_row(f"ray auto, {n} actor{'s' if n > 1 else ''}", report))
    return rows


def format_rows(rows: Sequence[ScaleRow]) -> str:
    """A Markdown table of the rows."""
    head = ("mode", "tasks", "turns", "wall s", "sessions/min", "turns/s", "Ray start s", "actors start s")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lines.append(f"| {r.mode} | {r.tasks} | {r.turns} | {r.wall_s:.1f} | {r.sessions_per_min:.1f} | "
                     f"{r.turns_per_s:.1f} | {r.ray_start_s:.1f} | {r.actors_start_s:.1f} |")
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ugotme.bench.replay_scale", description=__doc__.split("\n\n")[0])
    p.add_argument("dir", nargs="+", type=Path, help="session or recording folders")
    p.add_argument("--bundle", type=Path, action="append", required=True, help="bundle folder (repeatable)")
    p.add_argument("--actors", type=int, nargs="+", default=[1, 2], help="Ray actor counts to measure")
    p.add_argument("--no-ray", action="store_true", help="only the in-process row")
    p.add_argument("--json", type=Path, default=Path("replay_scale.json"), help="where the JSON goes")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    from ugotme.bench.machine import machine_info, machine_line, versions

    ray = not args.no_ray
    if ray and importlib.util.find_spec("ray") is None:
        sys.stderr.write("ray is not installed (pip install 'ugotme[cluster]'): in-process row only\n")
        ray = False
    rows = measure(args.dir, args.bundle, args.actors, ray)
    info = machine_info()
    sys.stdout.write(machine_line(info) + "\n\n" + format_rows(rows) + "\n")
    vers = versions()
    if ray:
        vers["ray"] = importlib.metadata.version("ray")
    args.json.write_text(json.dumps({"machine": info, "versions": vers, "rows": [asdict(r) for r in rows]},
                                    indent=1) + "\n", encoding="utf-8")
    sys.stdout.write(f"wrote {args.json}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
