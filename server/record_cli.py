"""Recording subcommands: `ugotme record-prune` (drop a session's frames) and, registered from
replay_cli.py, `ugotme replay` (recorded sessions through bundles, compared and scored)."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, TextIO

from ugotme import cli_args

from . import replay_cli
from .recording_reader import RecordingError

log = logging.getLogger(__name__)

__all__ = ["register", "PruneOptions", "run_prune", "write_atomic"]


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


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    p = sub.add_parser("record-prune", help="drop the frames of recorded sessions (turns are kept)",
                       description="Deletes frames.bin and frames.idx of the session DIR, or of every "
                                   "session under DIR; turns.jsonl and session.json stay. Prune finished "
                                   "sessions only (a running recorder keeps writing its open files).")
    p.add_argument("dir", type=cli_args.existing_dir,
                   help="a session folder or a recording folder (serve --record DIR)")
    p.add_argument("--keep-turns-only", action="store_true", help="drop the frames, keep the turns")
    p.set_defaults(func=_prune)

    replay_cli.register(sub)
