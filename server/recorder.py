"""``SessionRecorder``: the observer behind ``ugotme serve --record DIR``.

The server's threads only append events to the recorder's queue (never a disk write, never a
wait beyond a short lock); the recorder's own thread writes them. A dialogue reset ends the
session folder and the next event opens a new one. Frames are kept by ``frames``:

* ``all``: every accepted frame;
* ``turns``: only frames inside some turn's window (the engine's (start, end), ``TurnResult.window``):
  the thread holds recent frames in a bounded buffer until a turn decides, and frames that leave
  it uncovered are never written;
* ``none``: turns only.

Bounded: once ``max_bytes`` have been written in this run, frames stop being kept (said once in
the log, and in ``stats()``: ``frames_capped``) and turns go on being written. The queue holds at
most ``max_queue_bytes`` of frames; beyond it a frame is not kept (counted).
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Union

from ugotme.runtime.vision.events import FrameVision

from .observers import DialogueReset, FrameReceived, TurnAnswered, UtteranceBegan
from .recording_format import FRAME_MODES, private_dir
from .session_writer import SessionWriter, new_session_dir

log = logging.getLogger(__name__)

__all__ = ["RecordOptions", "SessionRecorder", "bundle_identity", "recorder_for", "DEFAULT_MAX_GB"]

DEFAULT_MAX_GB = 4.0
Event = Union[FrameReceived, TurnAnswered, DialogueReset, UtteranceBegan]


@dataclass(frozen=True)
class RecordOptions:
    """Where and what to record.

    frames: "all" | "turns" | "none" (see the module docstring). max_bytes: this run's recording
    size at which frames stop being kept. buffer_frames / buffer_bytes: the recent frames held for
    "turns" (a turn can only keep frames still held: about 25 s at 25 FPS by default).
    """

    root: Path
    frames: str = "turns"
    max_bytes: int = int(DEFAULT_MAX_GB * 2**30)
    buffer_frames: int = 640
    buffer_bytes: int = 256 * 2**20
    max_queue_bytes: int = 128 * 2**20

    def __post_init__(self) -> None:
        if self.frames not in FRAME_MODES:
            raise ValueError(f"frames {self.frames!r} not in {FRAME_MODES}")
        if self.max_bytes < 0 or self.buffer_frames < 1 or self.buffer_bytes < 1 or self.max_queue_bytes < 1:
            raise ValueError("max_bytes must be >= 0; buffer and queue sizes >= 1")


def bundle_identity(bundle_dir: Path, name: str, version: str) -> dict[str, str]:
    """The bundle as a turn line names it: name, version and the sha256 of its manifest (which
    holds every graph's hash, so it identifies the bundle's contents)."""
    digest = hashlib.sha256((Path(bundle_dir) / "manifest.json").read_bytes()).hexdigest()
    return {"name": name, "version": version, "sha256": digest}


class SessionRecorder:
    """An ``Observer`` that writes sessions under ``options.root`` on its own thread.

    meta: JSON-ready facts for session.json (server version, options); bundle: ``bundle_identity``.
    """

    def __init__(self, options: RecordOptions, meta: dict[str, Any], bundle: dict[str, str]) -> None:
        self.options = options
        self._meta = {**meta, "record": {"frames": options.frames, "max_bytes": options.max_bytes},
                      "bundle": bundle}
        self._bundle = bundle
        self.root = private_dir(Path(options.root))
        self._cond = threading.Condition()
        self._queue: deque[Event] = deque()  # guarded by _cond
        self._queued_frame_bytes = 0
        self._closing = False
        # owned by the writer thread (read unlocked by stats(): plain ints)
        self._writer: Optional[SessionWriter] = None
        self._sessions = 0
        self._session_start = time.time()
        self._recent: deque[FrameReceived] = deque()  # "turns": frames not yet decided
        self._recent_bytes = 0
        self._kept: set[tuple[int, float]] = set()  # ("turns") held frames already written this session
        self._counts = {"turns_written": 0, "frames_written": 0, "frames_not_kept": 0, "queue_dropped": 0,
                        "bytes_written": 0, "write_errors": 0}
        self.frames_capped = False
        self._turn_sessions: dict[int, Path] = {}  # turn id -> its session folder, guarded by _cond
        self._thread = threading.Thread(target=self._loop, name="ugotme-recorder", daemon=True)
        self._thread.start()
        log.info("recording sessions under %s (frames: %s, at most %.2f GB)", self.root, options.frames,
                 options.max_bytes / 2**30)

    # --- the Observer side (server threads: queue only) -------------------------------------
    def on_frame(self, frame: FrameReceived) -> None:
        if self.options.frames == "none":
            return
        with self._cond:
            if self._queued_frame_bytes + len(frame.data) > self.options.max_queue_bytes:
                self._counts["queue_dropped"] += 1
                return
            self._queued_frame_bytes += len(frame.data)
            self._queue.append(frame)
            self._cond.notify()

    def on_vision(self, vision: FrameVision) -> None:
        """Not recorded: the turn lines carry the faces each turn used."""

    def on_turn(self, turn: TurnAnswered) -> None:
        self._put(turn)

    def on_reset(self, reset: DialogueReset) -> None:
        self._put(reset)

    def on_utterance(self, hint: UtteranceBegan) -> None:
        self._put(hint)

    def _put(self, event: Event) -> None:
        with self._cond:
            self._queue.append(event)
            self._cond.notify()

    def close(self, timeout: float = 30.0) -> None:
        """Write what is queued, end the session, stop the thread."""
        with self._cond:
            self._closing = True
            self._cond.notify()
        self._thread.join(timeout)
        if self._thread.is_alive():
            log.warning("recorder did not finish within %.0f s; the session's last events are lost", timeout)

    def session_of(self, turn_id: int) -> Optional[Path]:
        """The session folder the turn ``turn_id`` was written to (None: not written, or not this run),
        so the live view can label it."""
        with self._cond:
            return self._turn_sessions.get(turn_id)

    def session_paths(self) -> list[Path]:
        """The session folders this run has written turns to, oldest first."""
        with self._cond:
            return list(dict.fromkeys(self._turn_sessions.values()))

    def stats(self) -> dict[str, Any]:
        """The recorder's counters (the ``recording`` field of the server's stats)."""
        writer = self._writer
        return {"dir": str(self.root), "frames": self.options.frames, "sessions": self._sessions,
                "session": writer.path.name if writer is not None else None,
                "frames_capped": self.frames_capped, "max_bytes": self.options.max_bytes, **self._counts}


    # --- the writer thread ------------------------------------------------------------------
    def _loop(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._closing:
                    self._cond.wait(0.5)
                batch = list(self._queue)
                self._queue.clear()
                self._queued_frame_bytes = 0
                closing = self._closing
            for event in batch:
                try:
                    self._handle(event)
                except Exception:  # the thread must outlive any one event (the server goes on)
                    self._counts["write_errors"] += 1
                    log.exception("recording: writing %s failed", type(event).__name__)
            if self._writer is not None:
                try:
                    self._writer.flush_frames()
                except OSError:
                    self._counts["write_errors"] += 1
                    log.exception("recording: flush failed")
            if closing and not batch:
                self._end_session("stop")
                return

    def _handle(self, event: Event) -> None:
        if isinstance(event, FrameReceived):
            if self.options.frames == "all":
                self._keep(event)
            else:
                self._hold(event)
        elif isinstance(event, TurnAnswered):
            self._turn(event)
        elif isinstance(event, UtteranceBegan):
            self._counts["bytes_written"] += self._session().add_hint(
                {"start": event.start, "person_id": event.person_id, "received_at": event.received_at})
        else:
            self._end_session("reset")
            self._session_start = event.at

    def _session(self) -> SessionWriter:
        if self._writer is None:
            self._sessions += 1
            path = new_session_dir(self.root, self._sessions)
            self._writer = SessionWriter(path, self._meta, self._session_start)
            self._counts["bytes_written"] += self._writer.bytes_written
            self._kept = set()
            log.info("recording session %s", path)
        return self._writer

    def _end_session(self, why: str) -> None:
        if self._writer is not None:
            self._writer.close(why)
            self._writer = None

    def _hold(self, frame: FrameReceived) -> None:
        """("turns") Hold a frame until a turn covers it or the buffer lets it go."""
        opt = self.options
        self._recent.append(frame)
        self._recent_bytes += len(frame.data)
        while self._recent and (len(self._recent) > opt.buffer_frames or self._recent_bytes > opt.buffer_bytes):
            gone = self._recent.popleft()
            self._recent_bytes -= len(gone.data)
            self._kept.discard((gone.seq, gone.timestamp))  # bounded: only held frames are remembered

    def _keep(self, frame: FrameReceived) -> None:
        if self._over_cap():
            self._counts["frames_not_kept"] += 1
            return
        writer = self._session()
        if self.options.frames == "turns":  # overlapping windows keep a frame once per session
            key = (frame.seq, frame.timestamp)
            if key in self._kept:
                return
            self._kept.add(key)
        self._counts["bytes_written"] += writer.add_frame(frame)
        self._counts["frames_written"] += 1

    def _over_cap(self) -> bool:
        if not self.frames_capped and self._counts["bytes_written"] >= self.options.max_bytes:
            self.frames_capped = True
            log.warning("recording reached %.3f GB (--record-max-gb): frames are no longer kept, turns still are",
                        self.options.max_bytes / 2**30)
        return self.frames_capped

    def _turn(self, turn: TurnAnswered) -> None:
        result = turn.result
        if self.options.frames == "turns" and result.window is not None:
            lo, hi = result.window
            for frame in self._recent:
                if lo <= frame.timestamp <= hi:
                    self._keep(frame)
        writer = self._session()
        self._counts["bytes_written"] += writer.add_turn(turn_record(turn, self._bundle))
        self._counts["turns_written"] += 1
        with self._cond:
            self._turn_sessions[result.turn_id] = writer.path


def turn_record(turn: TurnAnswered, bundle: dict[str, str]) -> dict[str, Any]:
    """One turns.jsonl line: the turn as asked, when, and the engine's reply."""
    reply = turn.result.as_record()
    return {"id": turn.result.turn_id, "text": turn.text, "speaker": turn.speaker,
            "from_robot": turn.from_robot, "start": turn.start, "end": turn.end, "duration": turn.duration,
            "person_id": turn.person_id, "received_at": turn.received_at, "answered_at": turn.answered_at,
            "reply": reply, "bundle": bundle}


def engine_options_record(options: object) -> dict[str, Any]:
    """An options dataclass (or a dict of flat options) as JSON-ready values (paths as strings), for
    session.json."""
    out: dict[str, Any] = {}
    items = options if isinstance(options, dict) else dataclasses.asdict(options)  # type: ignore[call-overload]
    for k, v in items.items():
        out[k] = str(v) if isinstance(v, Path) else v
    return out


def recorder_for(engine: Any, bundle_dir: Path, options: RecordOptions, server_options: object) -> SessionRecorder:
    """A SessionRecorder whose session.json names this server, its options and the engine's bundle."""
    from ugotme import __version__

    m = engine.manifest
    meta = {"server": f"ugotme {__version__}", "bundle_dir": str(bundle_dir),
            "server_options": engine_options_record(server_options),
            "engine_options": engine_options_record(engine.options.to_flat())}
    return SessionRecorder(options, meta, bundle_identity(bundle_dir, m.bundle_name, m.bundle_version))
