"""Classification figures as the paper reports them: per-class F1 and support-weighted F1.

numpy only (no torch, no sklearn), so the torch-free sides use it too: `ugotme eval` through the
runtime Engine and `ugotme replay` scoring labelled sessions. Conventions follow
``sklearn.metrics.f1_score(average="weighted")``: a class with no predictions and no gold examples
has F1 0 and weight 0; a class with precision + recall = 0 has F1 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ugotme.runtime.bundle.manifest import LABELS

# The column order of the paper's results table.
PAPER_ORDER: tuple[str, ...] = ("neutral", "surprise", "fear", "sadness", "joy", "disgust", "anger")

__all__ = ["F1Report", "f1_report", "confusion_matrix", "format_table", "PAPER_ORDER"]


@dataclass(frozen=True)
class F1Report:
    """Figures in percent (0..100), per class keyed by label name."""

    per_class: dict[str, float]
    support: dict[str, int]
    weighted_f1: float
    accuracy: float
    count: int


def confusion_matrix(gold: np.ndarray, pred: np.ndarray, num_classes: int) -> np.ndarray:
    """(C, C) int64, rows gold, columns predicted. gold/pred: (N,) ints in [0, C)."""
    gold = np.asarray(gold, dtype=np.int64).reshape(-1)
    pred = np.asarray(pred, dtype=np.int64).reshape(-1)
    if gold.shape != pred.shape:
        raise ValueError(f"gold {gold.shape} and pred {pred.shape} differ in length")
    for name, arr in (("gold", gold), ("pred", pred)):
        if arr.size and (arr.min() < 0 or arr.max() >= num_classes):
            raise ValueError(f"{name} labels outside [0, {num_classes})")
    cm = np.zeros((num_classes, num_classes), dtype=np.int64)
    np.add.at(cm, (gold, pred), 1)
    return cm


def f1_report(gold: Sequence[int], pred: Sequence[int], labels: Sequence[str] = LABELS) -> F1Report:
    """Per-class F1, weighted F1 (weights = gold support) and accuracy, in percent."""
    gold_a = np.asarray(gold, dtype=np.int64)
    pred_a = np.asarray(pred, dtype=np.int64)
    if gold_a.size == 0:
        raise ValueError("f1_report needs at least one example")
    cm = confusion_matrix(gold_a, pred_a, len(labels))
    tp = np.diag(cm).astype(np.float64)
    predicted = cm.sum(axis=0).astype(np.float64)
    support = cm.sum(axis=1).astype(np.float64)
    denom = predicted + support  # F1 = 2 tp / (2 tp + fp + fn) = 2 tp / (pred + support)
    f1 = np.divide(2.0 * tp, denom, out=np.zeros_like(tp), where=denom > 0)
    weighted = float((f1 * support).sum() / support.sum())
    return F1Report(per_class={name: 100.0 * float(f1[i]) for i, name in enumerate(labels)},
                    support={name: int(support[i]) for i, name in enumerate(labels)},
                    weighted_f1=100.0 * weighted, accuracy=100.0 * float(tp.sum() / gold_a.size),
                    count=int(gold_a.size))


def format_table(report: F1Report, title: str = "") -> str:
    """The paper's table layout: one header row, one row of F1 figures (2 decimals)."""
    cols = list(PAPER_ORDER) + ["w-F1"]
    values = [report.per_class[c] for c in PAPER_ORDER] + [report.weighted_f1]
    width = max(len(c) for c in cols) + 1
    head = "".join(c.rjust(width) for c in cols)
    row = "".join(f"{v:.2f}".rjust(width) for v in values)
    lines = [title] if title else []
    lines += [head, row, f"(n={report.count}, accuracy {report.accuracy:.2f})"]
    return "\n".join(lines)
