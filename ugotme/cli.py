"""The `ugotme` command line: one subcommand per module, each parsing into an options dataclass,
calling the library and returning an exit code. Subcommand modules import heavy libraries (torch)
inside their run functions only, so torch-free commands stay torch-free.

Failures end in one line on stderr and a non-zero exit: argument mistakes in argparse's style
(exit 2, before anything heavy starts; ugotme/cli_args.py), what the world refuses in the
subcommand's own words, an unexpected exception as its type and message (the traceback with
``--debug`` or ``UGOTME_DEBUG=1``); a closed stdout pipe (``| head``) ends quietly with 141."""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import logging
import os
import sys
from typing import Optional, Sequence

from ugotme import __version__, cli_args

# Each module defines register(subparsers) -> None; its parsers set `func` (args -> int).
_COMMAND_MODULES = (
    "ugotme.export.cli.export",        # export
    "ugotme.export.cli.train",  # train, extract-faces, eval
    "ugotme.runtime.cli",       # detect, infer, check
    "ugotme.server.cli",        # serve, keys
    "ugotme.robot_client.cli",  # robot
    "ugotme.demo_cli",          # demo
    "ugotme.bench.cli",         # bench
)


def build_parser() -> argparse.ArgumentParser:
    parser = cli_args.Parser(
        prog="ugotme", description="Real-time affective HRI: VL2E emotion recognition for Ameca.")
    parser.add_argument("--version", action="version", version=f"ugotme {__version__}")
    cli_args.add_common_options(parser, top=True)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMAND_MODULES:
        if importlib.util.find_spec(name) is None:
            continue  # subcommand not part of this build
        importlib.import_module(name).register(sub)
    seen: set[int] = set()
    for child in sub.choices.values():  # the same options after the subcommand; defaults in every help
        if id(child) in seen:
            continue
        seen.add(id(child))
        child.formatter_class = cli_args.HelpFormatter
        cli_args.add_common_options(child, top=False)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    debug = bool(getattr(args, "debug", False)) or os.environ.get("UGOTME_DEBUG", "") not in ("", "0")
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, not in the interpreter's last flush
        return code
    except BrokenPipeError:  # `ugotme detect ... | head -1`: the reader has what it wanted
        _silence_stdout()
        return EXIT_BROKEN_PIPE
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    except OSError as exc:  # the system refused a read or write nobody caught (a full disk, /dev/full)
        if debug:
            raise
        where = f"{exc.filename}: " if exc.filename else ""
        sys.stderr.write(f"ugotme {args.command}: error: {where}{exc.strerror or exc}\n")
        return EXIT_UNEXPECTED
    except Exception as exc:  # a failure nobody turned into a message: one line, unless --debug
        if debug:
            raise
        sys.stderr.write(f"ugotme {args.command}: error: {type(exc).__name__}: {exc} (unexpected; rerun "
                         "with --debug for the traceback and report it)\n")
        return EXIT_UNEXPECTED


EXIT_UNEXPECTED = 1
EXIT_INTERRUPTED = 130
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE, what a shell reports for a writer killed by a closed pipe


def _silence_stdout() -> None:
    """Point stdout at /dev/null so the interpreter's last flush does not fail again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):  # no real file descriptor (a test's capture)
        pass


if __name__ == "__main__":
    sys.exit(main())
