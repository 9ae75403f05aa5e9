"""Reading session recordings back (recording_format.py has the layout), and pruning their frames.

A recording cut short (a killed server) reads as far as it got: a torn last line of turns.jsonl
or frames.idx is skipped, and an index line pointing past the end of frames.bin is dropped.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Optional

from .recording_format import (FRAMES_FILE, HINTS_FILE, INDEX_FILE, SESSION_FILE, TURNS_FILE, is_session,
                               read_jsonl, write_private)

log = logging.getLogger(__name__)

__all__ = ["RecordedFrame", "RecordedSession", "RecordingError", "read_session", "session_dirs",
           "prune_frames"]


class RecordingError(ValueError):
    """A folder that is not a recording (or a session), or a session's files unreadable."""


@dataclass(frozen=True)
class RecordedFrame:
    """One frame's index entry (its bytes: ``RecordedSession.frame_bytes``)."""

    seq: int
    stamp: float
    fmt: str
    width: Optional[int]
    height: Optional[int]
    offset: int
    length: int
    received_at: float


@dataclass
class RecordedSession:
    """A session folder as read: its metadata, turn lines and frame index (receipt order)."""

    path: Path
    meta: dict[str, Any]
    turns: list[dict[str, Any]]
    frames: list[RecordedFrame] = field(default_factory=list)
    hints: list[dict[str, Any]] = field(default_factory=list)  # utterance starts: start, person_id, received_at
    torn: int = 0  # lines or frames dropped from torn tails

    def frame_bytes(self) -> Iterator[tuple[RecordedFrame, bytes]]:
        """Each frame with its bytes, in receipt order (frames.bin read sequentially)."""
        if not self.frames:
            return
        with open(self.path / FRAMES_FILE, "rb") as f:
            for frame in self.frames:
                f.seek(frame.offset)
                yield frame, f.read(frame.length)


def _frame(item: dict[str, Any]) -> Optional[RecordedFrame]:
    try:
        frame = RecordedFrame(int(item["seq"]), float(item["stamp"]), str(item["fmt"]), item.get("width"),
                              item.get("height"), int(item["offset"]), int(item["length"]),
                              float(item["received_at"]))
    except (KeyError, TypeError, ValueError):
        return None
    return frame if frame.offset >= 0 and frame.length >= 0 else None


def read_session(path: Path) -> RecordedSession:
    """Read one session folder (RecordingError when it is not one)."""
    path = Path(path)
    if not is_session(path):
        raise RecordingError(f"{path}: not a session folder (no {SESSION_FILE} or {TURNS_FILE})")
    try:
        meta = json.loads((path / SESSION_FILE).read_text(encoding="utf-8")) if (path / SESSION_FILE).exists() else {}
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RecordingError(f"{path / SESSION_FILE}: unreadable: {exc}") from exc
    turns, torn = read_jsonl(path / TURNS_FILE)
    index, torn_idx = read_jsonl(path / INDEX_FILE)
    size = (path / FRAMES_FILE).stat().st_size if (path / FRAMES_FILE).exists() else 0
    frames = []
    for item in index:
        frame = _frame(item)
        if frame is None or frame.offset + frame.length > size:
            torn_idx += 1
            continue
        frames.append(frame)
    frames.sort(key=lambda f: f.received_at)  # "turns" mode writes a turn's frames when it is answered
    hints, torn_hints = read_jsonl(path / HINTS_FILE)
    return RecordedSession(path, meta if isinstance(meta, dict) else {}, turns, frames, hints,
                           torn + torn_idx + torn_hints)


def session_dirs(path: Path) -> list[Path]:
    """``path`` itself when it is a session, else its session folders in name (time) order."""
    path = Path(path)
    if is_session(path):
        return [path]
    if not path.is_dir():
        raise RecordingError(f"{path}: no such folder")
    found = sorted(p for p in path.iterdir() if is_session(p))
    if not found:
        raise RecordingError(f"{path}: no session folders in it")
    return found


def _mark_pruned(session: Path) -> None:
    """session.json says when its frames were dropped (a replay then answers from text alone)."""
    meta_path = session / SESSION_FILE
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return
    if isinstance(meta, dict):
        meta["frames_pruned_at"] = time.time()
        write_private(meta_path, meta)


def prune_frames(path: Path) -> list[Path]:
    """Delete the frames (frames.bin, frames.idx) of the session ``path`` or of every session under
    it; turns and session.json stay. Returns the sessions pruned."""
    pruned = []
    for session in session_dirs(path):
        removed = False
        for name in (FRAMES_FILE, INDEX_FILE):
            try:
                os.remove(session / name)
                removed = True
            except FileNotFoundError:
                pass
        if removed:
            _mark_pruned(session)
            pruned.append(session)
            log.info("pruned the frames of %s", session)
    return pruned
