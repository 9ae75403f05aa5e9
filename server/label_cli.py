"""Labelling subcommands: `ugotme review DIR` (the operator page over a recorded session, with a
label control on each human turn) and `ugotme label DIR --import/--export FILE.csv`."""

from __future__ import annotations

import argparse
import errno
import io
import logging
import signal
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, TextIO

from ugotme import cli_args

from .recording_reader import RecordingError

log = logging.getLogger(__name__)

__all__ = ["register", "ReviewCommand", "LabelCommand", "run_review", "run_label", "DEFAULT_REVIEW_PORT"]

DEFAULT_REVIEW_PORT = 5563  # beside the live view's 5562, so both can run at once


@dataclass(frozen=True)
class ReviewCommand:
    """``ugotme review``: the session (or a recording holding one session), where to listen, who labels."""

    path: Path
    host: str = "127.0.0.1"
    port: int = DEFAULT_REVIEW_PORT
    annotator: Optional[str] = None


@dataclass(frozen=True)
class LabelCommand:
    """``ugotme label``: a session or a folder of sessions, and one of import / export (a CSV file;
    export to ``-``: standard output)."""

    path: Path
    import_csv: Optional[Path] = None
    export_csv: Optional[str] = None
    annotator: Optional[str] = None


def _one_session(path: Path) -> Path:
    from .recording_reader import session_dirs

    found = session_dirs(path)
    if len(found) > 1:
        names = ", ".join(p.name for p in found[:5]) + (", ..." if len(found) > 5 else "")
        raise RecordingError(f"{path} holds {len(found)} sessions ({names}): name one session folder")
    return found[0]


def run_review(cmd: ReviewCommand, out: Optional[TextIO] = None, stop: Optional[threading.Event] = None) -> int:
    """Serve the session until SIGINT/SIGTERM (the main thread) or ``stop``; prints the page's address."""
    from .view.access import ViewOptions, view_token
    from .view.labelling import default_annotator
    from .view.review import ReviewOptions, ReviewView

    out = out if out is not None else sys.stdout
    try:
        session = _one_session(cmd.path)
        token = view_token(cmd.host, True, False)  # no ZMQ socket here: off loopback, the token alone guards it
        opts = ReviewOptions(session, cmd.annotator or default_annotator(),
                             ViewOptions(host=cmd.host, port=cmd.port, token=token))
        review = ReviewView(opts).start()
    except RecordingError as exc:
        log.error("%s", exc)
        return 2
    except OSError as exc:
        log.error("cannot listen on %s:%d: %s%s", cmd.host, cmd.port, exc.strerror or exc,
                  "; choose another --port (0: any free)" if exc.errno == errno.EADDRINUSE else "")
        return 2
    stop = stop or threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        out.write(f"reviewing {session} ({len(review.session.turns)} turns, {len(review.session.frames)} "
                  f"frames): {review.url}\n")
        out.flush()
        while not stop.wait(0.5):  # a bounded wait, so a signal's handler runs promptly
            pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        review.close()
    return 0


def run_label(cmd: LabelCommand, out: Optional[TextIO] = None, err: Optional[TextIO] = None) -> int:
    """Import or export labels as CSV; an import's refused lines go to ``err`` as FILE:LINE: reason."""
    from ugotme.runtime.bundle.manifest import LABELS

    from .label_csv import export_labels, import_labels
    from .labels import LabelError, describe
    from .view.labelling import default_annotator

    out = out if out is not None else sys.stdout
    err = err if err is not None else sys.stderr
    if (cmd.import_csv is None) == (cmd.export_csv is None):
        log.error("say what to do: --import FILE.csv or --export FILE.csv")
        return 2
    try:
        if cmd.import_csv is not None:
            result = import_labels(cmd.import_csv, cmd.path, LABELS, cmd.annotator or default_annotator())
            for p in result.problems:
                err.write(f"{cmd.import_csv}:{p.line}: {p.message}\n")
            if result.problems:
                err.write(f"{cmd.import_csv}: {len(result.problems)} line(s) refused; no label was stored\n")
                return 2
            out.write(f"imported {result.stored} labels\n")
            return 0
        assert cmd.export_csv is not None
        buf = io.StringIO()
        n = export_labels(cmd.path, buf)
        if cmd.export_csv == "-":
            out.write(buf.getvalue())
        else:
            from .record_cli import write_atomic

            write_atomic(Path(cmd.export_csv), buf.getvalue())
            out.write(f"exported {n} labels to {cmd.export_csv}\n")
        return 0
    except RecordingError as exc:
        log.error("%s", exc)
        return 2
    except LabelError as exc:
        log.error("%s", describe(exc))
        return 2
    except (OSError, UnicodeDecodeError) as exc:
        log.error("%s", exc)
        return 2


def _export_target(text: str) -> str:
    return text if text == "-" else str(cli_args.writable_file(text))


def _review(args: argparse.Namespace) -> int:
    return run_review(ReviewCommand(args.dir, args.host, args.port, args.annotator))


def _label(args: argparse.Namespace) -> int:
    return run_label(LabelCommand(args.dir, args.import_csv, args.export_csv, args.annotator))


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    p = sub.add_parser("review", help="label a recorded session's human turns in the operator page",
                       description="Serves the operator page over a recorded session: its frames with the "
                                   "faces each turn used, the dialogue, the recorded answers, and a label "
                                   "control on each human turn (keys 1-7: the labels in order, 0: skip, "
                                   "j/k or arrows: select). Labels go to the session's labels.jsonl. "
                                   "Stops on Ctrl-C.")
    p.add_argument("dir", type=cli_args.existing_dir,
                   help="a session folder (or a recording folder holding exactly one session)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address the page binds; anything but loopback gets a random token in its URL "
                        "(plain HTTP: keep it on a private network)")
    p.add_argument("--port", type=cli_args.port, default=DEFAULT_REVIEW_PORT, help="page port (0: any free)")
    p.add_argument("--annotator", help="name stored with each label (default: your user name)")
    p.set_defaults(func=_review)

    p = sub.add_parser("label", help="import or export recorded sessions' labels as CSV (session,turn_id,label)",
                       description="CSV columns session,turn_id,label; session is the session folder's name "
                                   "under DIR. --import checks every line (known session, a human turn of "
                                   "it, a known label or skip) and stores nothing when one is refused. "
                                   "--export writes the last label of each labelled turn.")
    p.add_argument("dir", type=cli_args.existing_dir, help="a session folder or a folder of sessions")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--import", dest="import_csv", type=cli_args.existing_file, metavar="FILE.csv",
                      help="store the labels of this CSV file (appended: the last label of a turn wins)")
    what.add_argument("--export", dest="export_csv", type=_export_target, metavar="FILE.csv",
                      help="write the current labels here (- : standard output; whole or not at all)")
    p.add_argument("--annotator", help="name stored with imported labels (default: your user name)")
    p.set_defaults(func=_label)
