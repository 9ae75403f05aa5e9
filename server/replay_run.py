"""`ugotme replay` over many sessions and bundles: plan the sessions, run every (session, bundle)
task in this process or on Ray actors (``ugotme.cluster``, imported only then), read the sessions'
labels, and build one ``ReplayReport``. Either way the tasks run through ``SessionReplayer``, so
the answers, and every figure but the timings, are the same."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

from .replay import SessionReplay
from .replay_report import ReplayReport, build_report
from .replay_tasks import ReplaySettings, ReplayTask, SessionReplayer, TaskOutcome, make_tasks, plan_sessions

log = logging.getLogger(__name__)

__all__ = ["ReportOptions", "Progress", "run_report"]


@dataclass(frozen=True)
class ReportOptions:
    """Which sessions through which bundles, and where.

    ray: None runs in this process; "auto" starts a local Ray runtime; else a cluster address to join.
    actors: Ray actors (default: one per CPU of the cluster, at most one per task).
    max_retries: times a task is given again after the actor running it died.
    """

    recordings: tuple[Path, ...]
    bundles: tuple[Path, ...]
    settings: ReplaySettings = ReplaySettings()
    ray: Optional[str] = None
    actors: Optional[int] = None
    max_retries: int = 2

    def __post_init__(self) -> None:
        if not self.recordings or not self.bundles:
            raise ValueError("a replay needs at least one recording and one bundle")
        if self.actors is not None and self.actors < 1:
            raise ValueError("actors must be >= 1")


@dataclass(frozen=True)
class Progress:
    """Where a run stands, after each finished task (for a progress bar)."""

    tasks_done: int
    tasks: int
    turns_done: int
    turns: int
    elapsed_s: float
    worker_pid: int  # the process that ran the task just finished


ProgressFn = Callable[[Progress], None]


class _Tally:
    """Counts finished tasks and their turns for ``Progress``."""

    def __init__(self, tasks: list[ReplayTask], turns: dict[str, int], progress: Optional[ProgressFn]) -> None:
        self.tasks, self.turns, self.progress = tasks, turns, progress
        self.total_turns = sum(turns[t.session] for t in tasks)
        self.done = self.turns_done = 0
        self.t0 = time.perf_counter()

    def __call__(self, outcome: TaskOutcome) -> None:
        self.done += 1
        self.turns_done += self.turns[outcome.task.session]
        if self.progress is not None:
            self.progress(Progress(self.done, len(self.tasks), self.turns_done, self.total_turns,
                                   time.perf_counter() - self.t0, outcome.worker_pid))


def _bundle_versions(bundles: tuple[Path, ...]) -> list[tuple[str, str]]:
    """(path, name@version) of each bundle (ManifestError: not a bundle; before any work starts)."""
    from ugotme.runtime.bundle.manifest import Manifest

    out = []
    for b in bundles:
        m = Manifest.load(Path(b))
        out.append((str(b), f"{m.bundle_name}@{m.bundle_version}"))
    return out


def _labels(paths: list[str]) -> dict[str, dict[int, str]]:
    from .labels import read_labels

    return {p: {tid: lab.label for tid, lab in read_labels(Path(p)).items()} for p in paths}


def run_report(opts: ReportOptions, progress: Optional[ProgressFn] = None) -> ReplayReport:
    """Every session of ``opts.recordings`` through every bundle (RecordingError: a folder without
    sessions; ManifestError: a bundle that is not one; ClusterError: Ray missing or unreachable)."""
    t0 = time.perf_counter()
    versions = _bundle_versions(opts.bundles)
    planned, failures = plan_sessions(opts.recordings)
    tasks = make_tasks(planned, len(opts.bundles))
    tally = _Tally(tasks, {s.path: s.turns for s in planned}, progress)
    retries, workers, runner = 0, 1, "in-process"
    ray_start = actors_start = 0.0
    if opts.ray is None:
        replayer = SessionReplayer([str(b) for b in opts.bundles], opts.settings)
        outcomes = []
        try:
            for task in tasks:
                outcomes.append(replayer.run(task))
                tally(outcomes[-1])
        finally:
            replayer.close()
    else:
        from ugotme.cluster.replay import replay_on_ray

        run = replay_on_ray(opts.ray, opts.bundles, opts.settings, tasks, opts.actors, opts.max_retries, tally)
        outcomes, retries, workers = run.outcomes, run.retries, run.actors
        runner = f"ray {opts.ray}"
        ray_start, actors_start = run.runtime_s, run.actors_ready_s
    replays: list[list[SessionReplay]] = [[] for _ in opts.bundles]
    for outcome in outcomes:
        if outcome.replay is not None:
            replays[outcome.task.bundle].append(outcome.replay)
        elif outcome.failure is not None:
            failures.append(outcome.failure)
    report = build_report(versions, replays, _labels([s.path for s in planned]), failures,
                          len(planned) + sum(f.bundle is None and f.failed for f in failures))
    report.retries, report.workers, report.runner = retries, workers, runner
    report.ray_start_s, report.actors_start_s = ray_start, actors_start
    report.seconds = time.perf_counter() - t0
    return report
