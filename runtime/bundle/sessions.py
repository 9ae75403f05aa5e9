"""onnxruntime session creation with explicit thread settings (no host-core auto-sizing)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import onnxruntime as ort

log = logging.getLogger(__name__)


# onnxruntime session-time fusions left off: its SkipLayerNormalization CPU kernel is slower than the
# Add + LayerNormalization it replaces (docs/BENCHMARKS.md, Intel Xeon, "Per-stage latencies against
# PyTorch eager"); the exporter leaves that fusion out of its offline pass for the same reason.
SLOW_FUSIONS: tuple[str, ...] = ("SkipLayerNormFusion",)


@dataclass(frozen=True)
class SessionOptions:
    """Threading for one graph's session.

    Defaults suit a 2-core host where the vision worker and the turn path share the cores:
    spinning is off (measured here: spinning threads doubled MTCNN time when sessions share cores).
    ``spin_within_run``: the intra-op threads spin-wait between a run's operators and stop when the
    run returns (for sessions that run while the other work is parked: the turn path).
    """

    intra_op_threads: int = 1
    inter_op_threads: int = 1
    allow_spinning: bool = False
    spin_within_run: bool = False
    graph_optimization: str = "all"  # "all" | "extended" | "basic" | "disabled"
    disabled_optimizers: tuple[str, ...] = SLOW_FUSIONS  # onnxruntime optimizer names


_OPT_LEVELS = {
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    "disabled": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
}


def make_session(path: Path, options: SessionOptions = SessionOptions()) -> ort.InferenceSession:
    """Create a CPU session for ``path`` with exactly the thread settings in ``options``."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = max(1, int(options.intra_op_threads))
    so.inter_op_num_threads = max(1, int(options.inter_op_threads))
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = _OPT_LEVELS[options.graph_optimization]
    spin = "1" if options.allow_spinning or options.spin_within_run else "0"
    so.add_session_config_entry("session.intra_op.allow_spinning", spin)
    so.add_session_config_entry("session.inter_op.allow_spinning", spin)
    stop = options.spin_within_run and not options.allow_spinning
    so.add_session_config_entry("session.force_spinning_stop", "1" if stop else "0")
    so.log_severity_level = 3
    log.debug("session %s: intra=%d inter=%d spin=%s within-run=%s", Path(path).name,
              so.intra_op_num_threads, so.inter_op_num_threads, spin, options.spin_within_run)
    return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"],
                                disabled_optimizers=list(options.disabled_optimizers))
