"""Per-class logit offsets fitted on the dev split for weighted-F1 (a prior correction).

Cross-entropy training on MELD's skewed labels (neutral 47 % of train, fear and disgust 2.7 %)
leaves the classifier's decision thresholds tuned for accuracy, not for the support-weighted F1
the paper reports. Adding a per-class offset to the logits (``classifier.bias``, so the exported
graph carries it and nothing else changes) moves those thresholds. The offsets are fitted on dev
only (the split training already used for model selection), by coordinate ascent over a grid, and
:func:`cross_validate` tells from dev alone whether they carry over to utterances they were not
fitted on (two-fold over dialogues).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ugotme.metrics import f1_report

log = logging.getLogger(__name__)

GRID = tuple(float(x) for x in np.round(np.arange(-2.0, 2.0001, 0.1), 2))

__all__ = ["BiasFit", "fit_class_bias", "cross_validate", "GRID"]


@dataclass
class BiasFit:
    """Offsets (one per class, added to the logits) and the weighted-F1 before/after (percent)."""

    bias: list[float]
    weighted_f1_before: float
    weighted_f1_after: float
    rounds: int
    folds: list[dict[str, float]] = field(default_factory=list)  # cross_validate's held-out figures


def _wf1(logits: np.ndarray, gold: np.ndarray, bias: np.ndarray) -> float:
    return f1_report(gold, np.argmax(logits + bias, axis=1)).weighted_f1


def fit_class_bias(logits: np.ndarray, gold: Sequence[int], grid: Sequence[float] = GRID,
                   rounds: int = 3) -> BiasFit:
    """Coordinate ascent on weighted-F1: each round tries every grid value for each class's offset
    (the others fixed) and keeps the best (ties: the smaller offset). Offsets are centred (sum 0:
    only differences matter to argmax)."""
    logits = np.asarray(logits, np.float64)
    gold = np.asarray(gold, np.int64)
    if logits.ndim != 2 or len(logits) != len(gold) or len(gold) == 0:
        raise ValueError(f"logits (N, C) and gold (N,) needed, got {logits.shape} and {gold.shape}")
    bias = np.zeros(logits.shape[1])
    before = best = _wf1(logits, gold, bias)
    done = 0
    for done in range(1, rounds + 1):
        changed = False
        for c in range(logits.shape[1]):
            for v in sorted(grid, key=abs):
                trial = bias.copy()
                trial[c] = v
                score = _wf1(logits, gold, trial)
                if score > best + 1e-9:
                    best, bias, changed = score, trial, True
        if not changed:
            break
    bias -= bias.mean()
    log.info("class offsets %s: dev weighted-F1 %.2f -> %.2f (%d rounds)",
             np.round(bias, 2).tolist(), before, best, done)
    return BiasFit([float(b) for b in bias], before, best, done)


def cross_validate(logits: np.ndarray, gold: Sequence[int], groups: Sequence[int],
                   grid: Sequence[float] = GRID, rounds: int = 3) -> list[dict[str, float]]:
    """Two folds by group (dialogue id parity): offsets fitted on one half, weighted-F1 of the
    other half without and with them."""
    logits = np.asarray(logits, np.float64)
    gold = np.asarray(gold, np.int64)
    groups = np.asarray(groups)
    out = []
    for fold in (0, 1):
        held = (groups % 2) == fold
        if held.all() or not held.any():
            raise ValueError("cross_validate needs groups on both sides of the split")
        fit = fit_class_bias(logits[~held], gold[~held], grid, rounds)
        zero = np.zeros(logits.shape[1])
        out.append({"fold": fold, "held_out": int(held.sum()),
                    "held_out_wf1_before": _wf1(logits[held], gold[held], zero),
                    "held_out_wf1_after": _wf1(logits[held], gold[held], np.array(fit.bias))})
    return out


def calibrate_checkpoint(checkpoint: Path, meld_dir: Path, out: Path, batch_size: int = 32,
                         threads: int = 2) -> BiasFit:
    """Fit class offsets for a checkpoint written by ``ugotme train`` on its dev split (the same
    prompt, tokenizer and context as training), add them to ``classifier.bias`` and save to
    ``out`` (our format) with the fit recorded under ``extra["calibration"]``. A checkpoint that
    was calibrated already is refused (offsets would stack)."""
    import dataclasses
    import json
    import tempfile

    import torch

    from ugotme.export.training import meld
    from ugotme.export.models.checkpoint import load_checkpoint, save_checkpoint
    from ugotme.export.training.data import build_examples, text_config_for
    from ugotme.export.training.options import TrainError, TrainOptions
    from ugotme.export.training.runner import Runner, example_logits

    torch.set_num_threads(max(1, threads))
    loaded = load_checkpoint(Path(checkpoint), fmt="ugotme")
    extra = dict(loaded.info.get("extra") or {})
    if "calibration" in extra:
        raise TrainError(f"{checkpoint} is calibrated already (offsets {extra['calibration'].get('bias')})")
    options = dict((extra.get("training") or {}).get("options") or {})
    if not options:
        raise TrainError(f"{checkpoint}: no training options recorded (not written by `ugotme train`)")
    opts = TrainOptions.from_dict(options)
    model = loaded.model.eval()
    with tempfile.TemporaryDirectory() as work:
        text_cfg, tokenizer = text_config_for(Path(opts.text_encoder_dir), Path(work),
                                              max_tokens=opts.model.text_max_tokens,
                                              hidden_size=model.config.text_hidden,
                                              context_turns=opts.context_turns)
    dialogues = meld.read_split(Path(meld_dir), "dev")
    if opts.limit_dialogues > 0:  # as the run was trained (tests, smoke runs)
        dialogues = dialogues[:opts.limit_dialogues]
    examples = build_examples(dialogues, tokenizer, text_cfg)
    runner = Runner(model, dataclasses.replace(opts, faces_dir="", bf16=False), None, examples, None)
    logits = example_logits(runner, batch_size)
    gold = np.array([e.label for e in examples])
    fit = fit_class_bias(logits, gold)
    fit.folds = cross_validate(logits, gold, [e.dialogue_id for e in examples])
    with torch.no_grad():
        model.classifier.bias += torch.tensor(fit.bias, dtype=model.classifier.bias.dtype)
    extra["calibration"] = json.loads(json.dumps(dataclasses.asdict(fit) | {
        "split": "dev", "utterances": len(examples), "source": str(checkpoint),
        "method": "per-class logit offsets, coordinate ascent on dev weighted-F1 (export/training/calibrate.py)"}))
    save_checkpoint(Path(out), model, extra=extra)
    return fit
