"""Training VL2E on MELD: the paper's recipe as a preset, and CPU-sized runs.

Recipe (``PRESETS``, export/training/options.py):
  paper: AdamW lr 4e-7 for all parameters, weight decay 0.05, batch 16 x accumulation 2, 20 epochs,
         cosine schedule with 2 % warm-up, gradient clipping 10, best dev weighted-F1 kept; the
         reference variant padded exactly (256 tokens, 100 frame slots); face encoder fine-tuned.
  cpu:   the text encoder frozen except its top ``train_text_layers`` layers, a narrow fusion head,
         the masked variant with dynamic padding (exact for it), a few epochs, a higher learning
         rate for the new layers than for the pretrained ones.

The pieces live by job: options and presets in ``train_options``, data (prompt ids, the cached
frozen text states, faces, batches) in ``train_data``, the step's forward and evaluation in
``train_runner``, progress, checkpoint averaging and the state file in ``train_state``; this module
is the loop.

Resumable: after every epoch a training-state file ``<out>.state.pt`` (``train_state``) holds what
``resume=True`` needs to continue. The best model (by dev weighted-F1) is written in our checkpoint
format (``export/models/checkpoint.py``) to ``out`` whenever it improves; with checkpoint averaging, the
mean of the last epochs' weights replaces it when the mean is better on dev.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np
import torch
from torch import nn

from ugotme.runtime.bundle.manifest import LABELS, FacePreprocess, TextConfig

from ugotme.export.training import meld
from ugotme.export.models.checkpoint import save_checkpoint
from ugotme.metrics import F1Report, format_table
from ugotme.export.training.data import (Example, FaceStore, TextStateCache, build_examples, encoder_layers,
                                         index_batches, load_text_encoder, text_config_for)
from ugotme.export.training.options import PRESETS, TrainError, TrainOptions, architecture, options_for_preset
from ugotme.export.training.runner import Runner, evaluate_examples
from ugotme.export.training.state import (AverageRecord, Averaging, EpochRecord, Progress, read_state, resume,
                                          state_path, write_state)
from ugotme.export.models.vl2e import VL2E, VL2EConfig

log = logging.getLogger(__name__)

__all__ = ["TrainError", "TrainOptions", "TrainResult", "PRESETS", "options_for_preset", "train",
           "Example", "build_examples", "load_text_encoder", "text_config_for", "state_path"]


@dataclass
class TrainResult:
    """What a run returns: the checkpoint written, the best model's figures, the history."""

    checkpoint: str
    best_epoch: int  # the best single epoch, or the last averaged one when the average was kept
    best_dev_weighted_f1: float
    history: list[EpochRecord] = field(default_factory=list)
    seconds: float = 0.0
    utterances_with_faces: int = 0  # train + dev utterances that had a stored face sequence
    average: Optional[AverageRecord] = None

    @property
    def best_model(self) -> str:
        """What the checkpoint holds, in words ('epoch 4', 'mean of epochs 4, 5')."""
        return describe_best(self.best_epoch, self.average if self.average and self.average.kept else None)


def describe_best(best_epoch: int, kept_average: Optional[AverageRecord]) -> str:
    """'epoch 4' or 'mean of epochs 4, 5': what the checkpoint holds."""
    if kept_average is not None:
        return "mean of epochs " + ", ".join(str(e) for e in kept_average.epochs)
    return f"epoch {best_epoch}"


@dataclass
class _Run:
    """What the steps of one run share: its options, model, data, optimisation and output."""

    opts: TrainOptions
    out: Path
    text_cfg: TextConfig
    model: VL2E
    splits: dict[str, list[Example]]
    runners: dict[str, Runner]
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    steps_per_epoch: int
    with_faces: int  # train + dev utterances with a stored face sequence

    @property
    def trainable(self) -> dict[str, nn.Parameter]:
        """The parameters training changes, by name (what checkpoint averaging averages)."""
        return {n: p for n, p in self.model.named_parameters() if p.requires_grad}

    @property
    def eval_batch(self) -> int:
        """Batch size of dev evaluation."""
        return max(self.opts.batch_size, 32)


# --- the run -------------------------------------------------------------------------------------

def train(opts: TrainOptions) -> TrainResult:
    """Train, keep the best dev model in ``opts.out`` (our checkpoint format), return the figures."""
    t_start = time.monotonic()
    torch.set_num_threads(max(1, opts.threads))
    out = Path(opts.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    resume_state = read_state(state_path(out), opts) if opts.resume else None
    torch.manual_seed(opts.seed)
    np.random.seed(opts.seed)

    run = _prepare(opts, out)
    progress, averaging = Progress(), Averaging()
    if resume_state is not None:
        progress, averaging = resume(resume_state, run.model, run.optimizer, run.scheduler)
        log.info("resumed after epoch %d (best dev w-F1 %.2f at epoch %d)", progress.epoch, progress.best_f1,
                 progress.best_epoch)
    _train_epochs(run, progress, averaging)
    if not out.is_file():
        raise TrainError("no epoch ran (resumed a finished run without a checkpoint?)")
    finished = bool(progress.history) and progress.history[-1].epoch == opts.epochs
    if finished and opts.averaged_epochs and averaging.record is None:
        _try_average(run, progress, averaging)
    seconds = time.monotonic() - t_start
    result = TrainResult(str(out), progress.best_epoch, progress.best_f1, progress.history, seconds,
                         run.with_faces, averaging.record)
    log.info("done in %.0f s: best dev w-F1 %.2f (%s) -> %s", seconds, progress.best_f1, result.best_model, out)
    return result


def _prepare(opts: TrainOptions, out: Path) -> _Run:
    """Everything before the first epoch: data, model, caches, optimizer and schedule (in this
    order: the model's random initialisation follows the seed)."""
    text_encoder = load_text_encoder(Path(opts.text_encoder_dir))
    text_cfg, tokenizer = text_config_for(Path(opts.text_encoder_dir), out.with_name(out.name + ".tokenizer"),
                                          max_tokens=opts.model.text_max_tokens,
                                          hidden_size=int(text_encoder.config.hidden_size),
                                          context_turns=opts.context_turns)
    splits = {split: _split_examples(opts, split, tokenizer, text_cfg) for split in ("train", "dev")}
    model = VL2E(_model_config(opts, text_encoder, text_cfg), text_encoder=text_encoder)
    split_at = _freeze(model, opts)
    faces, with_faces = _face_stores(opts, splits, model)
    _log_sizes(model, opts)
    runners = _runners(opts, model, splits, faces, split_at)
    optimizer = torch.optim.AdamW(_param_groups(model, opts), weight_decay=opts.weight_decay)
    steps_per_epoch = math.ceil(math.ceil(len(splits["train"]) / opts.batch_size) / opts.accumulation)
    total = steps_per_epoch * opts.epochs
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, cosine_with_warmup(total, int(round(opts.warmup * total))))
    return _Run(opts, out, text_cfg, model, splits, runners, optimizer, scheduler, steps_per_epoch, with_faces)


def _split_examples(opts: TrainOptions, split: str, tokenizer: Any, text_cfg: TextConfig) -> list[Example]:
    """The examples of one MELD split (its first ``limit_dialogues`` dialogues when set)."""
    dialogues = meld.read_split(Path(opts.meld_dir), split)
    if opts.limit_dialogues > 0:
        dialogues = dialogues[:opts.limit_dialogues]
    examples = build_examples(dialogues, tokenizer, text_cfg)
    log.info("%s: %d utterances, mean %.1f tokens (training prompt, speaker names)", split,
             len(examples), float(np.mean([len(e.ids) for e in examples])))
    return examples


def _face_stores(opts: TrainOptions, splits: dict[str, list[Example]],
                 model: VL2E) -> tuple[dict[str, FaceStore], int]:
    """Each split's face sequences (embedded once when the face encoder is frozen) and how many
    utterances have one."""
    # MELD clip names repeat across splits (dia0_utt0 exists in train, dev and test): one folder
    # per split, <faces_dir>/<split>/<clip>.npz, as extract-faces writes them per split folder.
    faces: dict[str, FaceStore] = {}
    with_faces = 0
    if not opts.faces_dir:
        return faces, with_faces
    for split, ex in splits.items():
        faces[split] = FaceStore(Path(opts.faces_dir) / split, FacePreprocess(max_frames=opts.model.max_frames))
        found = faces[split].count([e.key for e in ex])
        with_faces += found
        log.info("faces: %d of %d %s utterances have a face sequence", found, len(ex), split)
        if not opts.train_face_encoder:
            faces[split].cache_embeddings(model.vision_encoder, [e.key for e in ex])
    return faces, with_faces


def _log_sizes(model: VL2E, opts: TrainOptions) -> None:
    """One line: the model's parameters, how many are trained and which parts."""
    n_train = sum(p.numel() for p in model.parameters() if p.requires_grad)
    log.info("VL2E %s: %.1f M parameters, %.2f M trained (top %s text layers, face encoder %s)",
             model.config.variant, sum(p.numel() for p in model.parameters()) / 1e6, n_train / 1e6,
             "all" if opts.train_text_layers < 0 else opts.train_text_layers,
             "trained" if opts.train_face_encoder else "frozen")


def _runners(opts: TrainOptions, model: VL2E, splits: dict[str, list[Example]], faces: dict[str, FaceStore],
             split_at: int) -> dict[str, Runner]:
    """A Runner per split over its cached text states (when the text encoder is partly frozen)."""
    caches = {}
    if opts.train_text_layers >= 0:
        for split, ex in splits.items():
            caches[split] = TextStateCache(model.context_encoder, ex, split_at, model.config.pad_id,
                                           bf16=opts.bf16 and split == "train")
    # Dev picks the checkpoint, so it is evaluated in float32, the precision the bundle runs in:
    # bfloat16 moved dev weighted-F1 by up to 0.2, more than the gaps between candidate epochs.
    eval_opts = dataclasses.replace(opts, bf16=False)
    return {s: Runner(model, opts if s == "train" else eval_opts, caches.get(s), ex, faces.get(s))
            for s, ex in splits.items()}


def _train_epochs(run: _Run, progress: Progress, averaging: Averaging) -> None:
    """The epochs from ``progress.epoch`` on (or until ``stop_after_epochs`` of them ran)."""
    opts = run.opts
    start_epoch = progress.epoch
    _set_train_modes(run)
    for epoch in range(start_epoch, opts.epochs):
        _run_epoch(run, epoch, progress, averaging)
        if opts.stop_after_epochs and epoch + 1 - start_epoch >= opts.stop_after_epochs:
            log.info("stopping after epoch %d as asked (resume with --resume)", epoch + 1)
            break


def _set_train_modes(run: _Run) -> None:
    """Train mode for what trains; the cached bottom layers and a frozen face encoder stay in eval."""
    model, opts = run.model, run.opts
    model.train()
    if opts.train_text_layers >= 0:
        # The cached bottom layers never run; keep the frozen face encoder in eval mode too.
        model.context_encoder.eval()
        for layer in run.runners["train"].top:
            layer.train()
    if not opts.train_face_encoder:
        model.vision_encoder.eval()


def _run_epoch(run: _Run, epoch: int, progress: Progress, averaging: Averaging) -> None:
    """Epoch ``epoch`` (0-based): train, evaluate on dev, keep the best, add to the average, write
    the state."""
    opts = run.opts
    t0 = time.monotonic()
    train_loss = _train_one_epoch(run, epoch, t0)
    _, report = evaluate_examples(run.runners["dev"], run.eval_batch)
    record = EpochRecord(epoch + 1, train_loss, report.weighted_f1, report.accuracy, report.per_class,
                         run.scheduler.get_last_lr()[-1], time.monotonic() - t0)
    progress.history.append(record)
    progress.epoch = epoch + 1
    log.info("epoch %d/%d: train loss %.4f, dev w-F1 %.2f, acc %.2f (%.0f s)\n%s", epoch + 1,
             opts.epochs, record.train_loss, report.weighted_f1, report.accuracy, record.seconds,
             format_table(report, f"dev after epoch {epoch + 1}"))
    if report.weighted_f1 > progress.best_f1:
        progress.best_f1, progress.best_epoch = report.weighted_f1, epoch + 1
        _save_best(run, progress)
    if opts.averaged_epochs and epoch + 1 > opts.epochs - opts.averaged_epochs:
        averaging.add(epoch + 1, run.trainable)
    write_state(state_path(run.out), run.model, run.optimizer, run.scheduler, opts, progress, averaging)


def _train_one_epoch(run: _Run, epoch: int, t0: float) -> float:
    """One pass over the shuffled train batches (an optimizer step every ``accumulation``
    batches); the mean train loss."""
    opts, runner, optimizer, scheduler = run.opts, run.runners["train"], run.optimizer, run.scheduler
    loss_fn = nn.CrossEntropyLoss()
    trainable = [p for p in run.model.parameters() if p.requires_grad]
    labels = torch.tensor([e.label for e in run.splits["train"]])
    batches = index_batches(run.splits["train"], opts.batch_size, np.random.default_rng(opts.seed + epoch), True)
    running, seen = 0.0, 0
    optimizer.zero_grad(set_to_none=True)
    for b, idx in enumerate(batches):
        loss = loss_fn(runner.logits(idx), labels[idx])
        (loss / opts.accumulation).backward()
        running += float(loss.detach()) * len(idx)
        seen += len(idx)
        if (b + 1) % opts.accumulation == 0 or b + 1 == len(batches):
            torch.nn.utils.clip_grad_norm_(trainable, opts.grad_clip)
            optimizer.step()
            scheduler.step()
            optimizer.zero_grad(set_to_none=True)
            step = (b + 1) // opts.accumulation
            if opts.log_every and step % opts.log_every == 0:
                log.info("epoch %d step %d/%d: loss %.4f, lr %.2e, %.0f s", epoch + 1, step,
                         run.steps_per_epoch, running / seen, scheduler.get_last_lr()[-1],
                         time.monotonic() - t0)
    return running / max(seen, 1)


def _try_average(run: _Run, progress: Progress, averaging: Averaging) -> None:
    """Evaluate the mean of the last epochs' weights on dev; save it as the checkpoint when it
    beats the best single epoch. The state keeps the last epoch's weights (resume goes on from
    them), so the live weights come back after."""
    with averaging.mean_loaded(run.trainable):
        _, report = evaluate_examples(run.runners["dev"], run.eval_batch)
        averaging.record = record = _average_record(averaging, report, progress.best_f1)
        _log_average(record, report, progress)
        if record.kept:  # the checkpoint is the mean, saved while it is loaded
            progress.best_f1, progress.best_epoch = record.dev_weighted_f1, record.epochs[-1]
            _save_best(run, progress, record)
    write_state(state_path(run.out), run.model, run.optimizer, run.scheduler, run.opts, progress, averaging)


def _average_record(averaging: Averaging, report: F1Report, best_f1: float) -> AverageRecord:
    """The mean's dev figures; kept when its weighted-F1 beats ``best_f1``."""
    return AverageRecord(list(averaging.epochs), report.weighted_f1, report.accuracy, dict(report.per_class),
                         report.weighted_f1 > best_f1)


def _log_average(record: AverageRecord, report: F1Report, progress: Progress) -> None:
    """The mean's figures next to the best single epoch's, and whether it is kept."""
    log.info("mean of the weights after epochs %s: dev w-F1 %.2f, acc %.2f (best single epoch %d: "
             "%.2f) -> %s\n%s", record.epochs, record.dev_weighted_f1, record.dev_accuracy, progress.best_epoch,
             progress.best_f1, "kept" if record.kept else "not kept",
             format_table(report, "dev, mean of epochs " + ", ".join(map(str, record.epochs))))


def _save_best(run: _Run, progress: Progress, average: Optional[AverageRecord] = None) -> None:
    """Write the model as it is now to ``run.out`` (our checkpoint format) with the run's record."""
    extra = {"training": {"options": run.opts.to_dict(), "best_epoch": progress.best_epoch,
                          "best_dev_weighted_f1": progress.best_f1,
                          "best_model": describe_best(progress.best_epoch, average),
                          "average": dataclasses.asdict(average) if average else None,
                          "history": [dataclasses.asdict(h) for h in progress.history],
                          "text_config": dataclasses.asdict(run.text_cfg), "labels": list(LABELS),
                          "torch": str(torch.__version__)}}
    # JSON round trip: only plain types reach the file (weights_only loading refuses str subclasses).
    save_checkpoint(run.out, run.model, extra=json.loads(json.dumps(extra)))


# --- optimisation --------------------------------------------------------------------------------

def _model_config(opts: TrainOptions, text_encoder: nn.Module, text_cfg: TextConfig) -> VL2EConfig:
    """``opts.model`` with its text side from the text encoder (sizes, config) and the tokenizer (pad id)."""
    return VL2EConfig.for_text_encoder(text_encoder.config, **architecture(opts.model), pad_id=text_cfg.pad_id)


def _freeze(model: VL2E, opts: TrainOptions) -> int:
    """Set requires_grad; return the number of frozen text layers (the cache split)."""
    layers = encoder_layers(model.context_encoder) if opts.train_text_layers >= 0 else None
    for p in model.context_encoder.parameters():
        p.requires_grad = opts.train_text_layers < 0
    split = 0
    if layers is not None:
        n = min(opts.train_text_layers, len(layers))
        split = len(layers) - n
        for layer in list(layers)[split:]:
            for p in layer.parameters():
                p.requires_grad = True
    for p in model.vision_encoder.parameters():
        p.requires_grad = opts.train_face_encoder
    return split


def _param_groups(model: VL2E, opts: TrainOptions) -> list[dict[str, Any]]:
    """AdamW groups: pretrained encoders at ``lr``, the new (fusion) layers at ``lr_new``."""
    pretrained, new = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (pretrained if name.startswith(("context_encoder.", "vision_encoder.")) else new).append(p)
    groups = []
    if pretrained:
        groups.append({"params": pretrained, "lr": opts.lr})
    if new:
        groups.append({"params": new, "lr": opts.lr_new})
    return groups


def cosine_with_warmup(total: int, warmup: int) -> Callable[[int], float]:
    """The lr factor of step ``step``: linear warm-up over ``warmup`` steps, then cosine to 0 at ``total``."""
    def factor(step: int) -> float:
        if warmup > 0 and step < warmup:
            return (step + 1) / warmup
        progress = (step - warmup) / max(1, total - warmup)
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))
    return factor
