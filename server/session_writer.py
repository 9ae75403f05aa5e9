"""One session folder being written (recording_format.py has the layout): the recorder thread's
only way to touch the disk. Appends only; ``flush`` hands the bytes to the OS, so a killed process
loses nothing flushed."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any, BinaryIO, Optional

from .observers import FrameReceived
from .recording_format import (FORMAT_VERSION, FRAMES_FILE, HINTS_FILE, INDEX_FILE, SESSION_FILE, TURNS_FILE,
                               open_append, private_dir, write_private)

log = logging.getLogger(__name__)

__all__ = ["SessionWriter", "new_session_dir"]


def new_session_dir(root: Path, number: int) -> Path:
    """A new, empty 0700 folder under ``root`` named by the UTC time and the session number."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    for k in range(1000):
        path = root / (f"{stamp}-{number:03d}" + (f"-{k}" if k else ""))
        try:
            path.mkdir(mode=0o700)
        except FileExistsError:
            continue
        return private_dir(path)
    raise FileExistsError(f"no free session folder name under {root}")


class SessionWriter:
    """The files of one session; ``bytes_written`` counts everything it wrote."""

    def __init__(self, path: Path, meta: dict[str, Any], started_at: float) -> None:
        self.path = path
        self._meta = {"format": FORMAT_VERSION, **meta, "started_at": started_at, "stopped_at": None,
                      "ended_by": None}
        self.bytes_written = write_private(path / SESSION_FILE, self._meta)
        self._turns = open_append(path / TURNS_FILE)
        self._frames: Optional[BinaryIO] = None
        self._index: Optional[BinaryIO] = None
        self._hints: Optional[BinaryIO] = None
        self._offset = 0
        self.turns = 0
        self.frames = 0

    def add_frame(self, frame: FrameReceived) -> int:
        """Append the frame's bytes and its index line (payload first, so an index line never points
        past the data); returns the bytes written."""
        if self._frames is None:
            self._frames = open_append(self.path / FRAMES_FILE)
            self._index = open_append(self.path / INDEX_FILE)
        assert self._index is not None
        self._frames.write(frame.data)
        line = json.dumps({"seq": frame.seq, "stamp": frame.timestamp, "fmt": frame.fmt, "width": frame.width,
                           "height": frame.height, "offset": self._offset, "length": len(frame.data),
                           "received_at": frame.received_at}).encode("utf-8") + b"\n"
        self._index.write(line)
        self._offset += len(frame.data)
        self.frames += 1
        n = len(frame.data) + len(line)
        self.bytes_written += n
        return n

    def add_hint(self, record: dict[str, Any]) -> int:
        """Append one utterance-start hint line (flushed with the frames); returns the bytes written."""
        if self._hints is None:
            self._hints = open_append(self.path / HINTS_FILE)
        line = json.dumps(record, allow_nan=False).encode("utf-8") + b"\n"
        self._hints.write(line)
        self.bytes_written += len(line)
        return len(line)

    def add_turn(self, record: dict[str, Any]) -> int:
        """Append one turn line and flush every file (frames first); returns the bytes written."""
        line = json.dumps(record, allow_nan=False).encode("utf-8") + b"\n"
        self.flush_frames()
        self._turns.write(line)
        self._turns.flush()
        self.turns += 1
        self.bytes_written += len(line)
        return len(line)

    def flush_frames(self) -> None:
        """Hand the frames and hints written so far to the OS."""
        for f in (self._frames, self._index, self._hints):
            if f is not None:
                f.flush()

    def close(self, ended_by: str) -> None:
        """Flush and close the files; session.json gets the stop time and why it ended."""
        self.flush_frames()
        for f in (self._frames, self._index, self._hints, self._turns):
            if f is not None:
                f.close()
        self._meta.update(stopped_at=time.time(), ended_by=ended_by, turns=self.turns, frames=self.frames)
        try:
            write_private(self.path / SESSION_FILE, self._meta)
        except OSError:
            log.exception("recording: cannot finish %s", self.path / SESSION_FILE)
