"""`ugotme demo`: the whole loop on this machine (server + robot client + a scripted dialogue)."""

from __future__ import annotations

import argparse
import logging
import signal
import threading

from ugotme import cli_args
from ugotme.errors import UGotMeError

log = logging.getLogger(__name__)

__all__ = ["register"]


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    p = sub.add_parser("demo", help="the whole loop on this machine: server + robot client + a scripted dialogue",
                       description="Builds the default bundle if missing (~/.cache/ugotme/default-bundle; "
                                   "rebuilt when the package ships other default weights than it was "
                                   "built from), then streams a synthetic scene and a short dialogue "
                                   "on loopback.")
    p.add_argument("--bundle", type=cli_args.existing_dir, help="serve this bundle instead of the cached default one")
    p.add_argument("--compat", action="store_true",
                   help="use the HumanoidVLE-compatible wire instead of the native protocol")
    from ugotme.server.cli import add_view_arguments  # stdlib-light: argparse helpers only

    add_view_arguments(p, 0)
    p.add_argument("--view-hold", type=cli_args.non_negative_float, default=120.0, metavar="S",
                   help="with --view: keep streaming S seconds after the dialogue so you can look (Ctrl-C ends it)")
    p.set_defaults(func=_demo)


def _demo(args: argparse.Namespace) -> int:
    from ugotme.demo import DemoOptions, run_demo  # the server and the robot client: loaded when run

    opts = DemoOptions(bundle=args.bundle, compat=args.compat, view=args.view, view_fps=args.view_fps,
                       view_hold_s=args.view_hold)
    stop = threading.Event()
    previous = signal.signal(signal.SIGINT, lambda *_: _interrupt(stop)) if args.view is not None else None
    try:
        return run_demo(opts, stop=stop)
    except (UGotMeError, RuntimeError, ValueError) as exc:
        log.error("demo failed: %s", exc)
        return 1
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)


def _interrupt(stop: threading.Event) -> None:
    """First Ctrl-C: end the view's hold (the summary still prints); a second one aborts."""
    if stop.is_set():
        raise KeyboardInterrupt
    stop.set()
