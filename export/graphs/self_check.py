"""Write an int8 graph's self-check sample: a few of its gate inputs with the fp32 graph's outputs,
which the runtime reruns at load on its own CPU (``ugotme.runtime.bundle.self_check``)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

import numpy as np

from ugotme.runtime.bundle.manifest import GateRecord, GraphSpec, SelfCheck, sha256_file
from ugotme.runtime.bundle.self_check import INPUT_PREFIX, REFERENCE_PREFIX, judge
from ugotme.runtime.bundle.sessions import SessionOptions, make_session

log = logging.getLogger(__name__)

__all__ = ["attach_self_check", "sample_name"]


def sample_name(int8_rel: str) -> str:
    """``text_encoder.int8.onnx`` -> ``text_encoder.int8.selfcheck.npz`` (beside the graph)."""
    rel = Path(int8_rel)
    return str(rel.with_name(rel.name.removesuffix(".onnx") + ".selfcheck.npz"))


def attach_self_check(spec: GraphSpec, bundle_dir: Path, feeds: dict[str, np.ndarray], output: str,
                      gates: Sequence[tuple[str, str, float]], inputs: str) -> SelfCheck:
    """Give ``spec``'s kept int8 file a self-check on ``feeds`` (a small sample of its gate inputs).

    ``gates``: (name, metric, threshold) of the export gates it repeats, metrics of
    ``runtime.bundle.self_check.METRICS``. Their values are measured here, on the exporting CPU, with the
    runtime's own metric code. Raises KeyError when ``spec`` kept no int8 file.
    """
    bundle_dir = Path(bundle_dir)
    int8 = spec.files["int8"]
    feeds = {k: np.ascontiguousarray(v) for k, v in feeds.items()}
    one = SessionOptions(intra_op_threads=1)
    ref = make_session(bundle_dir / spec.files["fp32"].file, one).run([output], feeds)[0]
    got = make_session(bundle_dir / int8.file, one).run([output], feeds)[0]
    records = [judge(GateRecord(name=name, metric=metric, value=0.0, threshold=threshold, inputs=inputs), got, ref)
               for name, metric, threshold in gates]
    rel = sample_name(int8.file)
    arrays = {INPUT_PREFIX + k: v for k, v in feeds.items()} | {REFERENCE_PREFIX + output: ref}
    with open(bundle_dir / rel, "wb") as fh:
        np.savez(fh, **arrays)
    check = SelfCheck(file=rel, sha256=sha256_file(bundle_dir / rel), output=output, gates=records)
    int8.self_check = check
    failed = [g for g in records if not g.passed]
    if failed:  # the sample is a subset of the gate's inputs, so this cannot happen on a passed gate
        log.warning("%s: self-check sample fails on the exporting CPU: %s", rel,
                    "; ".join(f"{g.metric} {g.value:.4g}" for g in failed))
    log.info("%s: self-check sample %.1f kB (%s)", rel, (bundle_dir / rel).stat().st_size / 1e3,
             "; ".join(f"{g.metric} {g.value:.4g}" for g in records))
    return check
