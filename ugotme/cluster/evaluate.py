"""`ugotme eval --ray`: MELD dialogues spread over Ray actors, one dialogue a task. Each actor is
a ``DialoguePlayer`` (export/training/evaluate.py), the class the in-process evaluation uses:
one engine opened once, every dialogue played from a reset, so the predictions are the same."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Sequence

import ray

from ugotme.export.training.evaluate import DialoguePlayer, EvalOptions, Prediction

from . import ClusterError
from .connect import connect
from .pool import run_pool

log = logging.getLogger(__name__)

__all__ = ["evaluate_on_ray"]


def evaluate_on_ray(opts: EvalOptions, engine_opts: Any, dialogues: Sequence[Any]) -> list[Prediction]:
    """The predictions of every dialogue, in dialogue order (ClusterError: one could not be played)."""
    with connect(opts.ray or "auto") as cluster:
        actor_class = ray.remote(num_cpus=1, max_restarts=0)(DialoguePlayer)
        bundle = Path(opts.bundle_dir)
        videos = Path(opts.videos_dir) if opts.videos_dir is not None else None
        run = run_pool(lambda: actor_class.remote(bundle, engine_opts, videos), list(dialogues),
                       opts.actors or cluster.cpus, opts.max_retries)
    if run.lost or run.errors:
        first = min([*run.lost, *run.errors])
        why = run.lost.get(first) or run.errors.get(first)
        raise ClusterError(f"{len(run.lost) + len(run.errors)} dialogues not evaluated; dialogue "
                           f"{dialogues[first].dialogue_id}: {why}")
    if run.retries:
        log.warning("%d dialogues given again after their actor died", run.retries)
    log.info("%d dialogues on %d actors (actors up in %.1f s)", len(dialogues), run.actors, run.actors_ready_s)
    return [p for preds in run.results for p in preds]
