"""The `ugotme` command line: one subcommand per module, each parsing into an options dataclass,
calling the library and returning an exit code. Subcommand modules import heavy libraries (torch)
inside their run functions only, so torch-free commands stay torch-free."""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import logging
import sys
from typing import Optional, Sequence

# Each module defines register(subparsers) -> None; its parsers set `func` (args -> int).
_COMMAND_MODULES = (
    "ugotme.export.cli",        # export
    "ugotme.export.train_cli",  # train, extract-faces, eval
    "ugotme.runtime.cli",       # detect, infer
    "ugotme.server.cli",        # serve, keys
    "ugotme.robot_client.cli",  # robot
    "ugotme.demo_cli",          # demo
    "ugotme.bench.cli",         # bench
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ugotme", description="Real-time affective HRI: VL2E emotion recognition for Ameca.")
    parser.add_argument("--log-level", default="INFO",
                        choices=["DEBUG", "INFO", "WARNING", "ERROR"], help="logging verbosity (stderr)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMAND_MODULES:
        if importlib.util.find_spec(name) is None:
            continue  # subcommand not part of this build
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
