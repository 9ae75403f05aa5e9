"""`ugotme demo`: the whole loop on this machine (server + robot client + a scripted dialogue)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from ugotme.errors import UGotMeError

log = logging.getLogger(__name__)

__all__ = ["register"]


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    p = sub.add_parser("demo", help="the whole loop on this machine: server + robot client + a scripted dialogue",
                       description="Builds the default bundle if missing (~/.cache/ugotme/default-bundle; "
                                   "rebuilt when the package ships other default weights than it was "
                                   "built from), then streams a synthetic scene and a short dialogue "
                                   "on loopback.")
    p.add_argument("--bundle", type=Path, help="serve this bundle instead of the cached default one")
    p.add_argument("--compat", action="store_true",
                   help="use the HumanoidVLE-compatible wire instead of the native protocol")
    p.set_defaults(func=_demo)


def _demo(args: argparse.Namespace) -> int:
    from ugotme.demo import DemoOptions, run_demo  # the server and the robot client: loaded when run

    try:
        return run_demo(DemoOptions(bundle=args.bundle, compat=args.compat))
    except (UGotMeError, RuntimeError) as exc:
        log.error("demo failed: %s", exc)
        return 1
