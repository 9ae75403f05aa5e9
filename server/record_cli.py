"""Recording subcommands: `ugotme record-prune` (drop a session's frames) and `ugotme replay`
(a recorded session through a bundle, compared with what was answered live)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Optional, TextIO

from ugotme import cli_args

from .recording_reader import RecordingError

if TYPE_CHECKING:
    from .replay import ReplayOptions, ReplaySummary, SessionReplay

log = logging.getLogger(__name__)

__all__ = ["register", "PruneOptions", "run_prune", "run_replay", "print_replay"]


@dataclass(frozen=True)
class PruneOptions:
    path: Path
    keep_turns_only: bool = False


def run_prune(opts: PruneOptions, out: Optional[TextIO] = None) -> int:
    from .recording_reader import prune_frames

    out = out if out is not None else sys.stdout
    if not opts.keep_turns_only:
        log.error("say what to prune: --keep-turns-only (drops the frames, keeps turns and session.json)")
        return 2
    try:
        pruned = prune_frames(opts.path)
    except RecordingError as exc:
        log.error("%s", exc)
        return 2
    for path in pruned:
        out.write(f"pruned {path}\n")
    return 0


def _fmt(v: Optional[float], spec: str = ".3f") -> str:
    return "-" if v is None else format(v, spec)


def print_replay(sessions: "list[SessionReplay]", summary: "ReplaySummary", out: TextIO) -> None:
    """Per human turn what changed against the recording, then the summary."""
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


def run_replay(opts: "ReplayOptions", json_out: Optional[Path] = None, out: Optional[TextIO] = None) -> int:
    from ugotme.runtime.errors import UGotMeError

    from .replay import replay_sessions

    out = out if out is not None else sys.stdout
    try:
        sessions, summary = replay_sessions(opts)
    except (RecordingError, UGotMeError, OSError) as exc:
        log.error("%s", exc)
        return 2
    print_replay(sessions, summary, out)
    if json_out is not None:
        doc = {"recording": str(opts.recording), "bundle": str(opts.bundle),
               "sessions": [dataclasses.asdict(s) for s in sessions], "summary": dataclasses.asdict(summary)}
        try:
            write_atomic(json_out, json.dumps(doc, indent=1) + "\n")
        except OSError as exc:
            log.error("cannot write --json %s: %s (the replay's figures are above)", json_out,
                      exc.strerror or exc)
            return 2
    return 0


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file beside it, moved into place: the file is
    whole or absent, never partial."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _prune(args: argparse.Namespace) -> int:
    return run_prune(PruneOptions(args.dir, args.keep_turns_only))


def _replay(args: argparse.Namespace) -> int:
    from .replay import ReplayOptions

    return run_replay(ReplayOptions(args.dir, args.bundle, vision=args.vision, precision=args.precision), args.json)


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    p = sub.add_parser("record-prune", help="drop the frames of recorded sessions (turns are kept)",
                       description="Deletes frames.bin and frames.idx of the session DIR, or of every "
                                   "session under DIR; turns.jsonl and session.json stay. Prune finished "
                                   "sessions only (a running recorder keeps writing its open files).")
    p.add_argument("dir", type=cli_args.existing_dir,
                   help="a session folder or a recording folder (serve --record DIR)")
    p.add_argument("--keep-turns-only", action="store_true", help="drop the frames, keep the turns")
    p.set_defaults(func=_prune)

    p = sub.add_parser("replay", help="run recorded sessions through a bundle and compare with the recording",
                       description="Feeds each recorded session's frames (as received, with their stamps) "
                                   "and turns into a fresh engine with the recorded options, and prints per "
                                   "turn what changed (emotion, top probability, expression by emotion, "
                                   "the frames whose faces were used) and a summary.")
    p.add_argument("dir", type=cli_args.existing_dir,
                   help="a session folder or a recording folder (serve --record DIR)")
    p.add_argument("--bundle", type=cli_args.existing_dir, required=True, help="bundle folder to replay through")
    p.add_argument("--json", type=cli_args.writable_file, metavar="FILE",
                   help="also write every turn's comparison and the summary here (whole or not at all)")
    p.add_argument("--vision", choices=("live", "exact"), default="live",
                   help="live: the vision worker as recorded, waited for after every frame (the live "
                        "answers of a server that kept up, exactly with --record-frames all); exact: every "
                        "window frame detected whole at its turn (no real-time bounds)")
    p.add_argument("--precision", choices=("auto", "fp32", "int8"),
                   help="override the recorded precision (default: as recorded)")
    p.set_defaults(func=_replay)
