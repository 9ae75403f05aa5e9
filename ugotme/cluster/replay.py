"""`ugotme replay --ray`: recorded sessions through bundles on Ray actors, one session through one
bundle a task. Each actor is a ``SessionReplayer`` (server/replay_tasks.py), the class the
in-process run uses, so it opens each bundle once and answers exactly as the in-process run does."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Sequence

import ray

from ugotme.server.replay_tasks import (ReplaySettings, ReplayTask, SessionFailure, SessionProblem, SessionReplayer,
                                        TaskOutcome)

from .connect import connect
from .pool import run_pool

log = logging.getLogger(__name__)

__all__ = ["ClusterReplay", "replay_on_ray"]


@dataclass
class ClusterReplay:
    """The outcomes in task order, tasks given again after a worker died, actors used, and what
    getting Ray and the actors up cost (s)."""

    outcomes: list[TaskOutcome]
    retries: int
    actors: int
    runtime_s: float
    actors_ready_s: float


def replay_on_ray(address: str, bundles: Sequence[Path], settings: ReplaySettings, tasks: Sequence[ReplayTask],
                  actors: Optional[int] = None, max_retries: int = 2,
                  on_outcome: Optional[Callable[[TaskOutcome], None]] = None) -> ClusterReplay:
    """Run ``tasks`` on ``actors`` actors (default: one per CPU of the cluster) at ``address``."""
    t0 = time.perf_counter()
    with connect(address) as cluster:
        runtime_s = time.perf_counter() - t0
        actor_class = ray.remote(num_cpus=1, max_restarts=0)(SessionReplayer)
        paths = [str(b) for b in bundles]
        run = run_pool(lambda: actor_class.remote(paths, settings), tasks, actors or cluster.cpus, max_retries,
                       on_result=(lambda _i, outcome: on_outcome(outcome)) if on_outcome else None)
    outcomes = []
    for i, task in enumerate(tasks):
        if i in run.lost:
            outcome = TaskOutcome(task, None, SessionFailure(task.session, SessionProblem.WORKER_LOST, run.lost[i],
                                                             task.bundle))
        elif i in run.errors:
            outcome = TaskOutcome(task, None, SessionFailure(task.session, SessionProblem.REPLAY_FAILED,
                                                             run.errors[i], task.bundle))
        else:
            outcome = run.results[i]
        outcomes.append(outcome)
    return ClusterReplay(outcomes, run.retries, run.actors, runtime_s, run.actors_ready_s)
