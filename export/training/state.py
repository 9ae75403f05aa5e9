"""A run's state between epochs: progress, checkpoint averaging, and the resumable state file.

After every epoch a training-state file ``<out>.state.pt`` holds the model, optimizer, scheduler,
epoch, history, the averaging sums and the RNG state as tensors and plain data
(``torch.load(weights_only=True)`` reads it); ``read_state`` checks it against the options of the
run that resumes it and ``resume`` puts it back into the model, optimizer and scheduler.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Optional

import torch
from torch import nn

from ugotme.export.training.options import TrainError, TrainOptions
from ugotme.export.models.vl2e import VL2E

log = logging.getLogger(__name__)

STATE_SUFFIX = ".state.pt"
STATE_FORMAT = "ugotme-train-state"

__all__ = ["EpochRecord", "AverageRecord", "Progress", "Averaging", "state_path", "write_state", "read_state",
           "resume", "STATE_SUFFIX", "STATE_FORMAT"]

# Options that may differ on resume (they do not change what is computed).
_RESUME_FREE = ("resume", "log_every", "threads", "command", "out", "stop_after_epochs")


@dataclass
class EpochRecord:
    """One epoch's figures: mean train loss, dev weighted-F1/accuracy (percent), last lr, seconds."""

    epoch: int
    train_loss: float
    dev_weighted_f1: float
    dev_accuracy: float
    dev_per_class: dict[str, float]
    lr: float
    seconds: float


@dataclass
class AverageRecord:
    """The mean of the trained weights at the ends of ``epochs``, evaluated on dev."""

    epochs: list[int]
    dev_weighted_f1: float
    dev_accuracy: float
    dev_per_class: dict[str, float]
    kept: bool  # True: it beat the best single epoch and is the checkpoint


@dataclass
class Progress:
    """How far a run is: epochs done, the best dev weighted-F1 so far and its epoch, the history."""

    epoch: int = 0
    best_f1: float = -1.0
    best_epoch: int = 0
    history: list[EpochRecord] = field(default_factory=list)


class Averaging:
    """Running sum of the trained weights at the ends of the last epochs (checkpoint averaging)."""

    def __init__(self, epochs: Optional[list[int]] = None, sums: Optional[dict[str, torch.Tensor]] = None,
                 record: Optional[AverageRecord] = None) -> None:
        self.epochs = list(epochs or [])
        self.sums = dict(sums or {})
        self.record = record  # set once the mean was evaluated (kept in the state: not evaluated twice)

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> "Averaging":
        """The averaging a state file holds (none yet for a state without it)."""
        data = state.get("average") or {}
        record = data.get("record")
        return cls(data.get("epochs"), data.get("sums"), AverageRecord(**record) if record else None)

    def to_state(self) -> dict[str, Any]:
        """Tensors and plain data for the state file."""
        record = json.loads(json.dumps(dataclasses.asdict(self.record))) if self.record else None
        return {"epochs": list(self.epochs), "sums": self.sums, "record": record}

    def add(self, epoch: int, params: dict[str, nn.Parameter]) -> None:
        """Add the weights ``params`` hold at the end of ``epoch`` to the sums (float32)."""
        with torch.no_grad():
            for name, p in params.items():
                value = p.detach().float()
                self.sums[name] = self.sums[name] + value if name in self.sums else value.clone()
        self.epochs.append(epoch)

    def mean(self, name: str) -> torch.Tensor:
        """The mean of parameter ``name`` over the added epochs."""
        return self.sums[name] / len(self.epochs)

    @contextmanager
    def mean_loaded(self, params: dict[str, nn.Parameter]) -> Iterator[None]:
        """Within the block ``params`` hold the mean; on exit they hold their live weights again."""
        missing = sorted(set(params) - set(self.sums))
        if missing:
            raise TrainError(f"checkpoint averaging: no sum for {missing[:3]} (state from another run?)")
        live = {n: p.detach().clone() for n, p in params.items()}
        with torch.no_grad():
            for name, p in params.items():
                p.copy_(self.mean(name).to(p.dtype))
        try:
            yield
        finally:
            with torch.no_grad():
                for name, value in live.items():
                    params[name].copy_(value)


def state_path(out: Path) -> Path:
    """Where the state file of checkpoint ``out`` lives (``<out>.state.pt``)."""
    out = Path(out)
    return out.with_name(out.name + STATE_SUFFIX)


def write_state(path: Path, model: VL2E, optimizer: torch.optim.Optimizer, scheduler: Any,
                opts: TrainOptions, progress: Progress, averaging: Averaging) -> None:
    """Write the state file atomically (a temporary file, then renamed)."""
    sched = scheduler.state_dict()  # plain data: lr_lambdas holds None for plain functions
    payload = {"format": STATE_FORMAT, "epoch": progress.epoch, "best_f1": progress.best_f1,
               "best_epoch": progress.best_epoch,
               "history": [dataclasses.asdict(h) for h in progress.history],
               "options": opts.to_dict(),
               "model": {k: v.detach().clone() for k, v in model.state_dict().items()},
               "optimizer": optimizer.state_dict(), "scheduler": sched,
               "rng_torch": torch.get_rng_state(), "average": averaging.to_state()}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    log.info("training state after epoch %d -> %s", progress.epoch, path)


def _comparable(opts: TrainOptions) -> dict[str, Any]:
    """The options as one flat dict of plain values (architecture fields as 'model.<field>')."""
    data = opts.to_dict()
    model = data.pop("model")
    return data | {f"model.{k}": v for k, v in model.items()}


def read_state(path: Path, opts: TrainOptions) -> dict[str, Any]:
    """The state file at ``path``, refused unless it was written by a run with the same ``opts``
    (but for ``_RESUME_FREE``); an option newer than the file reads as its default."""
    if not path.is_file():
        raise TrainError(f"--resume: no training state {path}")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise TrainError(f"{path}: not a training-state file")
    try:
        stored = _comparable(TrainOptions.from_dict(state["options"]))
    except (KeyError, TrainError) as exc:
        raise TrainError(f"{path}: unreadable options: {exc}") from exc
    current = _comparable(opts)
    diff = sorted(k for k in current if k not in _RESUME_FREE and stored.get(k) != current[k])
    if diff:
        raise TrainError(f"{path}: options differ from the stored run: "
                         + ", ".join(f"{k} {stored.get(k)!r} -> {current[k]!r}" for k in diff))
    return state


def resume(state: dict[str, Any], model: VL2E, optimizer: torch.optim.Optimizer,
           scheduler: Any) -> tuple[Progress, Averaging]:
    """Load ``state`` into the model, optimizer, scheduler and torch's RNG; its progress and averaging."""
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    scheduler.load_state_dict(state["scheduler"])
    torch.set_rng_state(state["rng_torch"])
    progress = Progress(int(state["epoch"]), float(state["best_f1"]), int(state["best_epoch"]),
                        [EpochRecord(**h) for h in state["history"]])
    return progress, Averaging.from_state(state)
