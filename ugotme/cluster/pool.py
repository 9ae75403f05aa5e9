"""A fixed set of Ray actors working through a list of tasks, one task in flight per actor.

Results come back by task index, whatever order the actors finish in, so a run's output does not
depend on how the work was spread. An actor whose process dies is replaced by a fresh one and its
task given again, up to ``max_retries`` times; a task that still fails is reported as lost.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Optional, Sequence

import ray
from ray.exceptions import RayActorError, RayTaskError

log = logging.getLogger(__name__)

__all__ = ["PoolRun", "run_pool"]


@dataclass
class PoolRun:
    """What the pool did: each task's value (None where lost or failed), the tasks whose actor died
    on every try, those that raised, how many tasks were given again after their actor died, and
    the actors' start-up wall time."""

    results: list[Any]
    lost: dict[int, str] = field(default_factory=dict)
    errors: dict[int, str] = field(default_factory=dict)
    retries: int = 0
    actors: int = 0
    actors_ready_s: float = 0.0


def run_pool(make_actor: Callable[[], Any], tasks: Sequence[Any], actors: int, max_retries: int = 2,
             on_result: Optional[Callable[[int, Any], None]] = None, method: str = "run") -> PoolRun:
    """Run ``actor.<method>.remote(task)`` for every task over ``actors`` actors from ``make_actor``
    (an ActorClass.remote call). ``on_result(index, value)`` runs in this process as each value
    arrives, before that actor gets its next task."""
    n = max(1, min(actors, len(tasks)))
    run = PoolRun([None] * len(tasks), actors=n)
    if not tasks:
        return run
    t0 = time.perf_counter()
    slots = [make_actor() for _ in range(n)]
    ray.get([a.pid.remote() for a in slots])  # every actor up (imports done, nothing opened yet)
    run.actors_ready_s = time.perf_counter() - t0
    queue: deque[tuple[int, int]] = deque((i, 0) for i in range(len(tasks)))
    in_flight: dict[Any, tuple[int, int, int]] = {}  # ref -> (slot, task index, attempt)

    def give(slot: int) -> None:
        if queue:
            index, attempt = queue.popleft()
            in_flight[getattr(slots[slot], method).remote(tasks[index])] = (slot, index, attempt)

    for slot in range(n):
        give(slot)
    while in_flight:
        (ref,), _ = ray.wait(list(in_flight), num_returns=1)
        slot, index, attempt = in_flight.pop(ref)
        try:
            value = ray.get(ref)
        except RayActorError as exc:
            log.warning("task %d: its actor died (%s); %s", index, type(exc).__name__,
                        "given again to a fresh actor" if attempt < max_retries else "giving up")
            try:
                ray.kill(slots[slot], no_restart=True)
            except (RayActorError, ValueError):
                pass
            slots[slot] = make_actor()
            if attempt < max_retries:
                run.retries += 1
                queue.appendleft((index, attempt + 1))
            else:
                run.lost[index] = f"its worker died {attempt + 1} times ({type(exc).__name__})"
            give(slot)
            continue
        except RayTaskError as exc:  # the task itself raised: giving it again would raise again
            log.error("task %d failed: %s", index, exc)
            run.errors[index] = f"{type(exc.cause).__name__ if exc.cause else 'error'}: {exc.cause or exc}"
            give(slot)
            continue
        run.results[index] = value
        if on_result is not None:
            on_result(index, value)
        give(slot)
    for actor in slots:
        ray.kill(actor, no_restart=True)
    return run
