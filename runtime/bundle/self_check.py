"""The int8 self-check: rerun an int8 graph's export sample on this CPU and judge it by the export gates.

The metrics here are the ones the exporter's gates use (the exporter computes a self-check's figures
with these same functions), so "passed at export" and "passes here" mean the same thing.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import onnxruntime as ort

from ugotme.runtime.errors import ManifestError
from ugotme.runtime.bundle.manifest import GateRecord, SelfCheck

log = logging.getLogger(__name__)

__all__ = ["METRICS", "CheckStatus", "SampleFile", "SelfCheckResult", "gate_value", "judge", "load_sample",
           "run_self_check", "INPUT_PREFIX", "REFERENCE_PREFIX"]

INPUT_PREFIX = "input/"
REFERENCE_PREFIX = "fp32/"


def _max_abs(got: np.ndarray, ref: np.ndarray) -> float:
    return float(np.max(np.abs(got.astype(np.float64) - ref.astype(np.float64)))) if ref.size else 0.0


def _max_abs_relative(got: np.ndarray, ref: np.ndarray) -> float:
    scale = float(np.max(np.abs(ref))) if ref.size else 0.0
    return _max_abs(got, ref) / scale if scale > 0 else _max_abs(got, ref)


def _rows(a: np.ndarray) -> np.ndarray:
    return a.astype(np.float64).reshape(-1, a.shape[-1])


def _cosine_min(got: np.ndarray, ref: np.ndarray) -> float:
    g, r = _rows(got), _rows(ref)
    cos = (g * r).sum(1) / (np.linalg.norm(g, axis=1) * np.linalg.norm(r, axis=1) + 1e-12)
    return float(cos.min()) if cos.size else 1.0


def _softmax(a: np.ndarray) -> np.ndarray:
    e = np.exp(a - a.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def _prob_diff(got: np.ndarray, ref: np.ndarray) -> float:
    return _max_abs(_softmax(got.astype(np.float64)), _softmax(ref.astype(np.float64)))


def _agreement(got: np.ndarray, ref: np.ndarray) -> float:
    a, e = got.argmax(-1).ravel(), ref.argmax(-1).ravel()
    return float(np.mean(a == e)) if a.size else 1.0


# metric name (GateRecord.metric) -> (function(got, ref), higher_is_better)
METRICS: dict[str, tuple[Callable[[np.ndarray, np.ndarray], float], bool]] = {
    "max_abs_diff": (_max_abs, False),
    "max_abs_diff_relative": (_max_abs_relative, False),  # max |got - ref| / max |ref|
    "cosine_min": (_cosine_min, True),  # smallest cosine between rows of the last axis
    "max_abs_prob_diff": (_prob_diff, False),  # softmax over the last axis (logits)
    "argmax_agreement": (_agreement, True),
}


def gate_value(metric: str, got: np.ndarray, ref: np.ndarray) -> float:
    """The figure of ``metric`` for ``got`` against the reference ``ref``."""
    if metric not in METRICS:
        raise ManifestError(f"self-check metric {metric!r} unknown; known: {sorted(METRICS)}")
    return METRICS[metric][0](np.asarray(got), np.asarray(ref))


def judge(gate: GateRecord, got: np.ndarray, ref: np.ndarray) -> GateRecord:
    """``gate`` (metric, threshold) measured on ``got`` vs ``ref``: a new record with value and verdict."""
    value = gate_value(gate.metric, got, ref)
    higher = METRICS[gate.metric][1]
    passed = value >= gate.threshold if higher else value <= gate.threshold
    return dataclasses.replace(gate, value=value, higher_is_better=higher, passed=bool(passed))


@dataclass(frozen=True)
class SampleFile:
    """A self-check sample as stored: the graph's feeds and the fp32 reference of one output."""

    feeds: dict[str, np.ndarray]
    reference: np.ndarray


def load_sample(path: Path, check: SelfCheck) -> SampleFile:
    """Read a self-check .npz (never unpickles: numeric arrays only)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise ManifestError(f"self-check sample {path}: unreadable: {exc}") from exc
    feeds = {k[len(INPUT_PREFIX):]: v for k, v in arrays.items() if k.startswith(INPUT_PREFIX)}
    key = REFERENCE_PREFIX + check.output
    if not feeds or key not in arrays:
        raise ManifestError(f"self-check sample {path}: needs {INPUT_PREFIX}* inputs and {key!r}, "
                            f"has {sorted(arrays)}")
    return SampleFile(feeds, arrays[key])


class CheckStatus(enum.Enum):
    """A self-check's outcome (the value is the code in JSON)."""

    PASSED = "passed"
    FAILED = "failed"


@dataclass(frozen=True)
class SelfCheckResult:
    """One int8 graph's self-check on this CPU: each gate as measured here, and its cost."""

    role: str
    file: str
    gates: tuple[GateRecord, ...]
    ms: float

    @property
    def status(self) -> CheckStatus:
        return CheckStatus.PASSED if all(g.passed for g in self.gates) else CheckStatus.FAILED

    @property
    def passed(self) -> bool:
        return self.status is CheckStatus.PASSED

    def figures(self) -> str:
        """``metric value (threshold t, export e)`` for each gate, for logs and the check command."""
        return "; ".join(f"{g.metric} {g.value:.4g} ({'>=' if g.higher_is_better else '<='} {g.threshold:.4g})"
                         for g in self.gates)


def run_self_check(role: str, bundle_dir: Path, file: str, check: SelfCheck,
                   session: ort.InferenceSession) -> SelfCheckResult:
    """Run ``check``'s sample through ``session`` (the int8 graph) and judge it by its gates."""
    sample = load_sample(Path(bundle_dir) / check.file, check)
    names = [o.name for o in session.get_outputs()]
    if check.output not in names:
        raise ManifestError(f"graph {role}: self-check output {check.output!r} not among {names}")
    if not check.gates:
        raise ManifestError(f"graph {role}: self-check {check.file} has no gates")
    t0 = time.perf_counter()
    got = session.run([check.output], sample.feeds)[0]
    ms = (time.perf_counter() - t0) * 1e3
    if got.shape != sample.reference.shape:
        raise ManifestError(f"graph {role}: self-check output shape {got.shape} != sample {sample.reference.shape}")
    return SelfCheckResult(role, file, tuple(judge(g, got, sample.reference) for g in check.gates), ms)
