"""What every subcommand shares on the command line: argument types that judge a value from the
command line alone (a port, a positive size, a JPEG quality, a file that must exist, a folder or file
that will be written), checks across arguments run by the parser itself, the help formatter that
shows defaults, and the options every subcommand takes (``--log-level``, ``-q``, ``-v``, ``--debug``).

An argument type raises ``argparse.ArgumentTypeError``, so argparse answers in its own style before
any model, socket or folder is touched::

  ugotme serve: error: argument --frame-port: 70000 is not a port (0-65535)

A check across arguments (``add_check``) raises ``UsageError`` naming its flag; the parser turns it
into the same one-line error and exit code 2. Standard library only.
"""

from __future__ import annotations

import argparse
import copy
import math
import os
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

__all__ = ["Parser", "HelpFormatter", "UsageError", "add_check", "add_common_options", "LOG_LEVELS",
           "port", "positive_int", "non_negative_int", "positive_float", "non_negative_float", "quality",
           "existing_file", "existing_dir", "file_or_stdin", "writable_dir", "writable_file",
           "distinct_ports", "EXIT_USAGE"]

EXIT_USAGE = 2
LOG_LEVELS: tuple[str, ...] = ("DEBUG", "INFO", "WARNING", "ERROR")
_CHECKS = "_ugotme_checks"

Check = Callable[[argparse.Namespace], None]


class UsageError(ValueError):
    """Arguments that are wrong together (two flags on one port, a bind that needs keys). ``flag``
    names the flag to fix; the message says why."""

    def __init__(self, flag: str, message: str) -> None:
        super().__init__(f"{flag}: {message}")
        self.flag = flag


def _shows_default(action: argparse.Action) -> bool:
    default = action.default
    return not (default is None or default is argparse.SUPPRESS or action.nargs == 0  # flags: on or off
                or not (action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE))
                or (isinstance(default, (list, tuple)) and not default))


class HelpFormatter(argparse.HelpFormatter):
    """Shows each option's default after its help (``(default: 5560)``), also for an option given no
    help, except where the help already speaks of its default or there is none to show (None, a
    flag that is on or off, a suppressed value)."""

    def _format_action(self, action: argparse.Action) -> str:
        if not action.help and action.help is not argparse.SUPPRESS and _shows_default(action):
            action = copy.copy(action)
            action.help = "(default: %(default)s)"
        return super()._format_action(action)

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text or not _shows_default(action):
            return text
        return f"{text} (default: %(default)s)"


class Parser(argparse.ArgumentParser):
    """An ArgumentParser that runs the checks added with ``add_check`` once its arguments are
    parsed, reporting a ``UsageError`` as its own error (usage line, ``PROG: error: ...``, exit 2).
    Subparsers made from it are Parsers too (argparse makes them of the parent's class)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def parse_known_args(self, args: Optional[Sequence[str]] = None,  # type: ignore[override]
                         namespace: Optional[argparse.Namespace] = None
                         ) -> tuple[argparse.Namespace, list[str]]:
        parsed, rest = super().parse_known_args(args, namespace)
        for check in getattr(self, _CHECKS, ()):
            try:
                check(parsed)
            except UsageError as exc:
                self.error(str(exc))
        return parsed, rest


def add_check(parser: argparse.ArgumentParser, check: Check) -> None:
    """Run ``check(args)`` once ``parser`` has parsed its arguments (it raises UsageError)."""
    checks = list(getattr(parser, _CHECKS, ()))
    checks.append(check)
    setattr(parser, _CHECKS, checks)


def _log_level(text: str) -> str:
    level = text.upper()
    if level not in LOG_LEVELS:
        raise argparse.ArgumentTypeError(f"{text!r} is not one of {', '.join(LOG_LEVELS)} (any case)")
    return level


def add_common_options(parser: argparse.ArgumentParser, top: bool) -> None:
    """``--log-level``, ``-q``, ``-v`` and ``--debug``: on the top parser with their defaults, on
    each subparser again (defaults suppressed), so they work before or after the subcommand."""
    def default(value: Any) -> Any:
        return value if top else argparse.SUPPRESS

    group = parser.add_argument_group("logging and errors")
    group.add_argument("--log-level", type=_log_level, default=default("INFO"), metavar="LEVEL",
                       help=f"logging verbosity on stderr: {', '.join(LOG_LEVELS)} (any case; default: INFO)")
    group.add_argument("-q", "--quiet", dest="log_level", action="store_const", const="WARNING",
                       default=argparse.SUPPRESS, help="warnings and errors only (--log-level WARNING)")
    group.add_argument("-v", "--verbose", dest="log_level", action="store_const", const="DEBUG",
                       default=argparse.SUPPRESS, help="everything (--log-level DEBUG)")
    group.add_argument("--debug", action="store_true", default=default(False),
                       help="show the Python traceback of a failure (for bug reports; also UGOTME_DEBUG=1)")


# --- argument types: each judges one value from the command line alone ------------------------

def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None


def _float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def port(text: str) -> int:
    """A TCP port, 0..65535 (0: any free port where the flag allows it)."""
    value = _int(text)
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"{value} is not a port (0-65535)")
    return value


def positive_int(text: str) -> int:
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def non_negative_int(text: str) -> int:
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def positive_float(text: str) -> float:
    value = _float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def non_negative_float(text: str) -> float:
    value = _float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return value


def fraction(text: str) -> float:
    """A share, 0..1."""
    value = _float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"{text} is not a share between 0 and 1")
    return value


def quality(text: str) -> int:
    """A JPEG quality, 1..100."""
    value = _int(text)
    if not 1 <= value <= 100:
        raise argparse.ArgumentTypeError(f"{value} is not a JPEG quality (1-100)")
    return value


def existing_file(text: str) -> Path:
    """A file that must exist and be readable."""
    path = Path(text)
    if not path.exists():
        raise argparse.ArgumentTypeError(f"{path}: no such file")
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{path}: not a file")
    if not os.access(path, os.R_OK):
        raise argparse.ArgumentTypeError(f"{path}: not readable (permissions)")
    return path


def existing_dir(text: str) -> Path:
    """A folder that must exist and be readable."""
    path = Path(text)
    if not path.exists():
        raise argparse.ArgumentTypeError(f"{path}: no such folder")
    if not path.is_dir():
        raise argparse.ArgumentTypeError(f"{path}: not a folder")
    if not os.access(path, os.R_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"{path}: not readable (permissions)")
    return path


def file_or_stdin(text: str) -> str:
    """``-`` (standard input) or a file that must exist; returned as given."""
    if text != "-":
        existing_file(text)
    return text


def _nearest_existing(path: Path) -> Path:
    probe = path.absolute()
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    return probe


def writable_dir(text: str) -> Path:
    """A folder that will be written: an existing writable folder, or one that can be created
    (its nearest existing parent is a writable folder). Nothing is created here."""
    path = Path(text)
    if path.exists():
        if not path.is_dir():
            raise argparse.ArgumentTypeError(f"{path}: exists and is not a folder")
        if not os.access(path, os.W_OK | os.X_OK):
            raise argparse.ArgumentTypeError(f"{path}: not writable (permissions)")
        return path
    parent = _nearest_existing(path)
    if not parent.is_dir():
        raise argparse.ArgumentTypeError(f"{path}: cannot be created ({parent} is not a folder)")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"{path}: cannot be created ({parent} is not writable)")
    return path


def writable_file(text: str) -> Path:
    """A file that will be written: its folder exists and is writable, and the path is not a folder."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{path}: is a folder, not a file")
    parent = path.absolute().parent
    if not parent.is_dir():
        raise argparse.ArgumentTypeError(f"{path}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise argparse.ArgumentTypeError(f"{path}: not writable (permissions)")
    return path


def distinct_ports(ports: Sequence[tuple[str, Optional[int]]]) -> None:
    """Raise UsageError when two flags name the same port (0 and None: chosen later, never equal)."""
    seen: dict[int, str] = {}
    for flag, value in ports:
        if not value:
            continue
        if value in seen:
            raise UsageError(flag, f"port {value} is also {seen[value]}'s; give each socket its own port")
        seen[value] = flag


def add_ray_options(parser: argparse.ArgumentParser, work: str, ray_help: str) -> None:
    """``--ray ADDRESS`` and ``--actors N`` (the cluster extra), with the check that --actors needs
    --ray; ``work``: what is spread over the actors (e.g. "the sessions")."""
    parser.add_argument("--ray", metavar="ADDRESS",
                        help=f"spread {work} over Ray actors (the cluster extra): 'auto' starts a local Ray "
                             f"runtime on this machine's cores, any other value joins that cluster; {ray_help}")
    parser.add_argument("--actors", type=positive_int,
                        help="with --ray: how many actors (default: one per CPU of the cluster)")
    add_check(parser, _actors_need_ray)


def _actors_need_ray(args: argparse.Namespace) -> None:
    if args.actors is not None and args.ray is None:
        raise UsageError("--actors", "only means something with --ray")
