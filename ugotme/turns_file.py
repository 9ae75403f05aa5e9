"""Reading a turns file (JSON lines) the same way everywhere: `ugotme infer --turns` and
`ugotme robot --turns` (README: "Turns files").

UTF-8 (a leading byte-order mark is skipped), one JSON object a line; blank lines and lines whose
first non-blank character is ``#`` are comments. Every error names ``FILE:LINE``. A turn ends at
``end`` (``at`` is the same key under the robot script's older name) and began at ``start``, or
``duration`` seconds before its end; ``from_robot`` (also ``robot``) marks the robot's own
sentence. Standard library only.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable, Iterator

__all__ = ["TurnsFileError", "json_lines", "json_line", "rename_keys"]

_BOM = b"\xef\xbb\xbf"


class TurnsFileError(ValueError):
    """A turns file that cannot be read or holds a malformed line (the message starts FILE:LINE)."""


def json_lines(path: Path, fail: Callable[[str], Exception] = TurnsFileError) -> Iterator[tuple[int, dict[str, Any]]]:
    """(line number, JSON object) for every line of ``path`` that is not blank or a ``#`` comment.
    Raises ``fail(message)`` (TurnsFileError by default) naming FILE:LINE, or OSError when the file
    cannot be read."""
    data = Path(path).read_bytes()
    if data.startswith(_BOM):
        data = data[len(_BOM):]
    for n, raw in enumerate(data.splitlines(), start=1):
        where = f"{path}:{n}"
        try:
            line = raw.decode("utf-8").strip()
        except UnicodeDecodeError as exc:
            raise fail(f"{where}: not UTF-8 (byte 0x{raw[exc.start]:02x} at column {exc.start + 1})") from None
        obj = json_line(line, where, fail)
        if obj is not None:
            yield n, obj


def json_line(line: str, where: str, fail: Callable[[str], Exception] = TurnsFileError) -> dict[str, Any] | None:
    """One line's JSON object; None for a blank or ``#`` comment line; ``fail(message)`` naming ``where``
    for anything else (the robot's stdin lines are read with it too)."""
    line = line.strip()
    if not line or line.startswith("#"):
        return None
    try:
        obj = json.loads(line)
    except json.JSONDecodeError as exc:
        raise fail(f"{where}: not JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise fail(f"{where}: expected a JSON object, got {type(obj).__name__}")
    return obj


def rename_keys(obj: dict[str, Any], aliases: dict[str, str], where: str,
                fail: Callable[[str], Exception] = TurnsFileError) -> dict[str, Any]:
    """``obj`` with each key of ``aliases`` renamed to its value (``{"at": "end"}``); both names in one
    line is refused."""
    out = dict(obj)
    for alias, key in aliases.items():
        if alias in out:
            if key in out:
                raise fail(f"{where}: '{alias}' and '{key}' name the same thing; give one")
            out[key] = out.pop(alias)
    return out
