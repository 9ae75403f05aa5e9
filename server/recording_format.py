"""The on-disk layout of a session recording (README "Session recording"), shared by the writer and
the reader: file names, private creation (folders 0700, files 0600), and JSON-lines reading that
tolerates a torn last line (a killed server stops mid-write).

A session folder holds ``session.json`` (written at the start, replaced atomically at the end),
``turns.jsonl`` (one JSON object per turn, appended and flushed per turn), and, when frames are
kept, ``frames.bin`` (the frame payloads exactly as received, back to back) with ``frames.idx``
(one JSON line per frame: seq, stamp, fmt, width, height, offset, length, received_at), and
``hints.jsonl`` (the robot's utterance-start hints: start, person_id, received_at), so a replay can
feed the engine what the live one got, in the same order. ``labels.jsonl`` holds the annotators'
labels of its human turns (appended by ``ugotme review`` and ``ugotme label``; server/labels.py).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any, BinaryIO

log = logging.getLogger(__name__)

__all__ = ["FORMAT_VERSION", "SESSION_FILE", "TURNS_FILE", "FRAMES_FILE", "INDEX_FILE", "HINTS_FILE",
           "LABELS_FILE", "FRAME_MODES", "private_dir", "open_append", "write_private", "read_jsonl", "is_session"]

FORMAT_VERSION = 1
SESSION_FILE = "session.json"
TURNS_FILE = "turns.jsonl"
FRAMES_FILE = "frames.bin"
INDEX_FILE = "frames.idx"
HINTS_FILE = "hints.jsonl"
LABELS_FILE = "labels.jsonl"
FRAME_MODES = ("all", "turns", "none")  # serve --record-frames
DIR_MODE = 0o700
FILE_MODE = 0o600


def private_dir(path: Path) -> Path:
    """Create ``path`` (and missing parents) readable by the owner only; an existing folder is
    tightened to 0700 (a recording holds faces and speech)."""
    path.mkdir(mode=DIR_MODE, parents=True, exist_ok=True)
    if path.stat().st_mode & 0o777 != DIR_MODE:
        os.chmod(path, DIR_MODE)
    return path


def open_append(path: Path) -> BinaryIO:
    """Open ``path`` for appending, created 0600 (never more, whatever the umask)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, FILE_MODE)
    os.fchmod(fd, FILE_MODE)
    return os.fdopen(fd, "ab")


def write_private(path: Path, data: dict[str, Any]) -> int:
    """Replace ``path`` with ``data`` as JSON, atomically (a temporary 0600 file renamed over it);
    returns the bytes written."""
    raw = (json.dumps(data, indent=1, sort_keys=True) + "\n").encode("utf-8")
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, FILE_MODE)
    try:
        os.fchmod(fd, FILE_MODE)
        os.write(fd, raw)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    return len(raw)


def read_jsonl(path: Path) -> tuple[list[dict[str, Any]], int]:
    """The JSON objects of ``path``, one per line, and how many lines were skipped: a torn last line
    (no newline, or not JSON) is expected after a crash; a bad line elsewhere is logged and skipped."""
    if not path.exists():
        return [], 0
    lines = path.read_bytes().split(b"\n")
    out: list[dict[str, Any]] = []
    skipped = 0
    last = len(lines) - 1
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            item = json.loads(line)
        except (UnicodeDecodeError, json.JSONDecodeError):
            item = None
        if not isinstance(item, dict):
            skipped += 1
            if i != last:
                log.warning("%s:%d: not a JSON object, skipped", path, i + 1)
            continue
        out.append(item)
    return out, skipped


def is_session(path: Path) -> bool:
    """Whether ``path`` is a session folder (it holds session.json or turns.jsonl)."""
    return path.is_dir() and ((path / SESSION_FILE).exists() or (path / TURNS_FILE).exists())
