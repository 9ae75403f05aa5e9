"""Shared export plumbing: torch -> ONNX with the manifest's declared signature, a torch-free
run of the exported file, and gate records (parity/accuracy figures written into the manifest)."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ugotme.runtime.bundle.manifest import GateRecord, GraphFile, GraphSignature, sha256_file
from ugotme.runtime.bundle.sessions import SessionOptions, make_session

log = logging.getLogger(__name__)

OPSET = 17


class ExportError(RuntimeError):
    """An export step failed or a parity gate did not pass where passing is required."""


def export_onnx(module: torch.nn.Module, example_inputs: Sequence[torch.Tensor], path: Path,
                signature: GraphSignature, opset: int = OPSET) -> Path:
    """Export ``module`` with the names of ``signature``; string axes become dynamic axes.

    Uses the TorchScript exporter (dynamo=False): its graphs load in onnxruntime's transformer
    optimizer and keep our input/output names exactly.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    dynamic_axes: dict[str, dict[int, str]] = {}
    for spec in (*signature.inputs, *signature.outputs):
        axes = {i: d for i, d in enumerate(spec.shape) if isinstance(d, str)}
        if axes:
            dynamic_axes[spec.name] = axes
    module = module.eval()
    with torch.no_grad():
        torch.onnx.export(
            module, tuple(example_inputs), str(path),
            input_names=[s.name for s in signature.inputs],
            output_names=[s.name for s in signature.outputs],
            dynamic_axes=dynamic_axes, opset_version=opset, do_constant_folding=True,
            dynamo=False)
    log.info("exported %s (%.1f MB)", path.name, path.stat().st_size / 1e6)
    return path


def run_onnx(path: Path, feeds: dict[str, np.ndarray], threads: int = 2) -> list[np.ndarray]:
    """Run an ONNX file once on CPU (the same session factory the runtime uses)."""
    sess = make_session(Path(path), SessionOptions(intra_op_threads=threads))
    return sess.run(None, feeds)


def max_abs_gate(name: str, actual: np.ndarray, expected: np.ndarray, threshold: float,
                 inputs: str) -> GateRecord:
    value = float(np.max(np.abs(np.asarray(actual, np.float64) - np.asarray(expected, np.float64))))
    return GateRecord(name=name, metric="max_abs_diff", value=value, threshold=threshold,
                      higher_is_better=False, passed=bool(value <= threshold), inputs=inputs)


def relative_max_abs_gate(name: str, actual: np.ndarray, expected: np.ndarray, scale: float, threshold: float,
                          inputs: str) -> GateRecord:
    """max |actual - expected| / ``scale`` (metric ``max_abs_diff_relative``)."""
    gate = max_abs_gate(name, np.asarray(actual) / scale, np.asarray(expected) / scale, threshold, inputs)
    gate.metric = "max_abs_diff_relative"
    return gate


def agreement_gate(name: str, actual: np.ndarray, expected: np.ndarray, threshold: float,
                   inputs: str) -> GateRecord:
    """Share of rows whose argmax agrees (logits or probabilities, last axis)."""
    a = np.asarray(actual).argmax(-1).ravel()
    e = np.asarray(expected).argmax(-1).ravel()
    value = float(np.mean(a == e)) if a.size else 1.0
    return GateRecord(name=name, metric="argmax_agreement", value=value, threshold=threshold,
                      higher_is_better=True, passed=bool(value >= threshold), inputs=inputs)


def cosine_gate(name: str, actual: np.ndarray, expected: np.ndarray, threshold: float,
                inputs: str) -> GateRecord:
    """Smallest cosine similarity between matching rows (embeddings)."""
    a = np.asarray(actual, np.float64).reshape(len(actual), -1)
    e = np.asarray(expected, np.float64).reshape(len(expected), -1)
    cos = (a * e).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(e, axis=1) + 1e-12)
    value = float(cos.min()) if cos.size else 1.0
    return GateRecord(name=name, metric="cosine_min", value=value, threshold=threshold,
                      higher_is_better=True, passed=bool(value >= threshold), inputs=inputs)


def require(gates: Sequence[GateRecord], what: str) -> None:
    """Raise ExportError if any gate failed (fp32 parity gates must pass)."""
    failed = [g for g in gates if not g.passed]
    for g in gates:
        log.info("gate %-6s %s: %s %s = %.3g (threshold %.3g)", "PASS" if g.passed else "FAIL",
                 what, g.name, g.metric, g.value, g.threshold)
    if failed:
        raise ExportError(f"{what}: parity gates failed: " + "; ".join(
            f"{g.name} {g.metric}={g.value:.3g} (threshold {g.threshold:.3g})" for g in failed))


EXTERNAL_DATA_MIN_BYTES = 4 << 20  # graphs at least this large keep their weights in a separate file


def externalize_weights(bundle_dir: Path, record: GraphFile,
                        min_bytes: int = EXTERNAL_DATA_MIN_BYTES) -> GraphFile:
    """Move a large graph's weights into ``<file>.data`` beside it (ONNX external data) and return
    its updated record. onnxruntime maps that file, so the packed weights it builds replace the
    originals instead of doubling them (docs/BENCHMARKS.md); small graphs and graphs already split
    are returned as they are."""
    import onnx

    path = Path(bundle_dir) / record.file
    if record.data_file or path.stat().st_size < min_bytes:
        return record
    from onnx.external_data_helper import set_external_data

    data_rel = str(Path(record.file).with_name(Path(record.file).name + ".data"))
    data = Path(bundle_dir) / data_rel
    if data.exists():
        raise ExportError(f"{data} exists already: the weights would be appended to it")
    model = onnx.load(str(path))
    # Marked here rather than by onnx.save(save_as_external_data=True), which refuses when a file
    # of that name lies in the working directory (onnx 1.23 checks the location against the cwd).
    for tensor in model.graph.initializer:
        if tensor.HasField("raw_data") and len(tensor.raw_data) >= 1024:
            set_external_data(tensor, Path(data_rel).name)
    onnx.save(model, str(path))
    del model
    data.chmod(path.stat().st_mode & 0o777)  # onnx creates it private; the bundle's files share one mode
    log.info("%s: weights in %s (%.1f MB)", record.file, data_rel, data.stat().st_size / 1e6)
    return dataclasses.replace(record, sha256=sha256_file(path), size_bytes=path.stat().st_size,
                               data_file=data_rel, data_sha256=sha256_file(data),
                               data_size_bytes=data.stat().st_size)


def graph_file(bundle_dir: Path, rel: str, precision: str, quantization: str = "",
               gates: Sequence[GateRecord] = ()) -> GraphFile:
    """The manifest record of one exported file (hash and size read from disk)."""
    path = Path(bundle_dir) / rel
    return GraphFile(file=rel, sha256=sha256_file(path), size_bytes=path.stat().st_size,
                     precision=precision, quantization=quantization, gates=list(gates))
