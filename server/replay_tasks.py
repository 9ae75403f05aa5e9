"""The unit of work of a many-bundle replay: one recorded session through one bundle.

``plan_sessions`` finds the sessions under the given folders and sets aside those that cannot be
scored (unreadable, no turns, frames pruned) with a ``SessionProblem``; ``SessionReplayer`` runs
tasks, opening each bundle once (``BundleCache``), in this process or inside a cluster actor, so
both give the same answers. A failed task is an outcome with its problem, never an exception.
"""

from __future__ import annotations

import enum
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

from ugotme.runtime.errors import UGotMeError

from .recording_reader import RecordingError, read_session, session_dirs
from .replay import SessionReplay, replay_session
from .replay_engines import BundleCache

log = logging.getLogger(__name__)

__all__ = ["SessionProblem", "FAILURES", "SessionFailure", "PlannedSession", "ReplaySettings", "ReplayTask",
           "TaskOutcome", "SessionReplayer", "plan_sessions", "make_tasks"]


class SessionProblem(enum.Enum):
    """Why a session (or one bundle's replay of it) is not in the figures, or what to know about it."""

    CORRUPT = "corrupt"  # session.json or the folder unreadable
    NO_TURNS = "no_turns"  # nothing to replay
    FRAMES_PRUNED = "frames_pruned"  # record-prune dropped its frames: a replay would be text alone
    REPLAY_FAILED = "replay_failed"  # the engine refused the bundle, the options or the session
    WORKER_LOST = "worker_lost"  # the process replaying it died on every try
    TORN_LINES = "torn_lines"  # (replayed) lines or frames dropped from torn tails


FAILURES = frozenset(p for p in SessionProblem if p is not SessionProblem.TORN_LINES)


@dataclass(frozen=True)
class SessionFailure:
    """A session left out (``bundle`` None: by every bundle) or noted, and why."""

    path: str
    problem: SessionProblem
    detail: str = ""
    bundle: Optional[int] = None  # index into the bundles

    @property
    def failed(self) -> bool:
        return self.problem in FAILURES


@dataclass(frozen=True)
class PlannedSession:
    """A session to replay: its folder and how many turns it holds (progress, totals)."""

    path: str
    turns: int
    human_turns: int


@dataclass(frozen=True)
class ReplaySettings:
    """How every session is replayed (server/replay.py): vision mode, precision override, hash check."""

    vision: str = "live"
    precision: Optional[str] = None
    verify_hashes: bool = True


@dataclass(frozen=True)
class ReplayTask:
    """Session ``session`` through bundle number ``bundle``; ``index`` orders the results."""

    index: int
    session: str
    bundle: int


@dataclass
class TaskOutcome:
    """A task's replay, or the failure that stopped it; where and how long it ran."""

    task: ReplayTask
    replay: Optional[SessionReplay]
    failure: Optional[SessionFailure] = None
    seconds: float = 0.0
    worker_pid: int = 0


def plan_sessions(recordings: Sequence[Path]) -> tuple[list[PlannedSession], list[SessionFailure]]:
    """Every session under ``recordings`` once (a folder given twice, or a session and its root),
    in the order given; the unscoreable ones as failures. RecordingError: a folder with none."""
    seen: set[Path] = set()
    planned: list[PlannedSession] = []
    failures: list[SessionFailure] = []
    for root in recordings:
        for path in session_dirs(Path(root)):
            real = path.resolve()
            if real in seen:
                continue
            seen.add(real)
            try:
                session = read_session(path)
            except (RecordingError, OSError) as exc:
                failures.append(SessionFailure(str(path), SessionProblem.CORRUPT, str(exc)))
                continue
            if not session.turns:
                failures.append(SessionFailure(str(path), SessionProblem.NO_TURNS))
                continue
            if session.meta.get("frames_pruned_at") is not None:
                failures.append(SessionFailure(str(path), SessionProblem.FRAMES_PRUNED,
                                               "frames dropped by record-prune"))
                continue
            if session.torn:
                failures.append(SessionFailure(str(path), SessionProblem.TORN_LINES,
                                               f"{session.torn} torn lines or frames skipped"))
            human = sum(not t.get("from_robot") for t in session.turns)
            planned.append(PlannedSession(str(path), len(session.turns), human))
    return planned, failures


def make_tasks(sessions: Sequence[PlannedSession], bundles: int) -> list[ReplayTask]:
    """Session-major: every bundle replays a session before the next session starts."""
    return [ReplayTask(i * bundles + b, s.path, b) for i, s in enumerate(sessions) for b in range(bundles)]


class SessionReplayer:
    """Runs ``ReplayTask``s through its bundles, each opened once (the first task that needs it)."""

    def __init__(self, bundles: Sequence[str], settings: ReplaySettings) -> None:
        self.bundles = [Path(b) for b in bundles]
        self.settings = settings
        self._cache = BundleCache()

    def run(self, task: ReplayTask) -> TaskOutcome:
        s = self.settings
        t0 = time.perf_counter()
        failure = None
        replay = None
        try:
            replay = replay_session(read_session(Path(task.session)), self.bundles[task.bundle], s.vision,
                                    s.precision, s.verify_hashes, engine_for=self._cache)
        except RecordingError as exc:
            failure = SessionFailure(task.session, SessionProblem.CORRUPT, str(exc), task.bundle)
        except (UGotMeError, OSError, ValueError) as exc:
            log.warning("%s through %s failed: %s", task.session, self.bundles[task.bundle], exc)
            failure = SessionFailure(task.session, SessionProblem.REPLAY_FAILED, f"{type(exc).__name__}: {exc}",
                                     task.bundle)
        return TaskOutcome(task, replay, failure, time.perf_counter() - t0, os.getpid())

    def pid(self) -> int:
        """This worker's process id (a cluster actor's, for logs and tests)."""
        return os.getpid()

    def close(self) -> None:
        self._cache.close()
