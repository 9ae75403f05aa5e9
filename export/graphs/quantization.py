"""int8 quantization: static QDQ of CNN graphs with real calibration inputs, dynamic int8 of
transformer MatMuls, and a latency probe.

Static (calibrated) QDQ int8 is what makes the CNNs faster here; dynamic int8 quantizes
activations at run time and is about 5x slower than fp32 on these convolutions (DESIGN.md 4), so
it is never used for CNNs.

Weights are 7-bit (``reduce_range``: -64..63) in both recipes, so that no int8 kernel onnxruntime
picks can saturate: on AVX2 and AVX-512BW without VNNI its u8s8 GEMM sums pairs of u8 x s8 products
in int16, and 2 x 255 x 127 overflows it while 2 x 255 x 64 does not (``runtime/bundle/cpu.py``).
VNNI and AMX accumulate in int32 and lose only the eighth bit's precision (docs/BENCHMARKS.md).
"""

from __future__ import annotations

import logging
import tempfile
import time
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import onnxruntime as ort
from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat,
                                      QuantType, quantize_static)
from onnxruntime.quantization.shape_inference import quant_pre_process

from ugotme.runtime.bundle.sessions import SessionOptions, make_session

log = logging.getLogger(__name__)

# Weights quantized to 7 bits: the largest |int8 weight| either recipe writes is 64 (see above).
REDUCE_RANGE = True
MAX_ABS_INT8_WEIGHT = 64


def fold_initializer_identities(model) -> int:
    """Let every node read an initializer directly where the exporter put an Identity in between
    (it does so for a module applied twice, e.g. VL2E's one cross-modal transformer used in both
    directions); the quantizer only quantizes MatMuls whose weight is an initializer. Returns how
    many Identity nodes were removed."""
    inits = {i.name for i in model.graph.initializer}
    outputs = {o.name for o in model.graph.output}
    alias = {n.output[0]: n.input[0] for n in model.graph.node
             if n.op_type == "Identity" and n.input[0] in inits and n.output[0] not in outputs}
    if not alias:
        return 0
    kept = [n for n in model.graph.node if not (n.op_type == "Identity" and n.output[0] in alias)]
    for node in kept:
        for k, name in enumerate(node.input):
            if name in alias:
                node.input[k] = alias[name]
    del model.graph.node[:]
    model.graph.node.extend(kept)
    return len(alias)


def quantize_dynamic_int8(fp32_path: Path, int8_path: Path) -> None:
    """Dynamic per-channel int8 (7-bit weights) of every MatMul with a constant weight (shared
    weights included: ``fold_initializer_identities``). Raises whatever onnxruntime's quantizer raises."""
    import onnx
    from onnxruntime.quantization import quantize_dynamic

    fp32_path, int8_path = Path(fp32_path), Path(int8_path)
    with tempfile.TemporaryDirectory(dir=int8_path.parent, prefix=".dq-") as tmp:
        source = fp32_path
        model = onnx.load(str(fp32_path))
        folded = fold_initializer_identities(model)
        if folded:
            source = Path(tmp) / "folded.onnx"
            onnx.save(model, str(source))
            log.info("%s: %d shared weights read directly for quantization", fp32_path.name, folded)
        del model
        # DefaultTensorType: shape inference cannot type outputs of the fused com.microsoft ops.
        quantize_dynamic(str(source), str(int8_path), per_channel=True, weight_type=QuantType.QInt8,
                         reduce_range=REDUCE_RANGE,
                         extra_options={"MatMulConstBOnly": True, "DefaultTensorType": onnx.TensorProto.FLOAT})


class ArrayCalibrationReader(CalibrationDataReader):
    """Feeds one array per calibration step to the graph input ``input_name``."""

    def __init__(self, input_name: str, arrays: Iterable[np.ndarray]) -> None:
        self._feeds = iter([{input_name: np.ascontiguousarray(a, dtype=np.float32)} for a in arrays])

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._feeds, None)


def quantize_static_qdq(fp32_path: Path, int8_path: Path, input_name: str,
                        calibration: Sequence[np.ndarray], *, per_channel: bool = True,
                        preprocess: bool = True, keep_fp32_prefixes: Sequence[str] = (),
                        percentile: float | None = None) -> Path:
    """Write a static QDQ int8 copy of ``fp32_path`` calibrated (MinMax) on ``calibration``.

    ``calibration``: real inputs in the graph's own layout and normalisation (each one run).
    ``preprocess`` runs onnxruntime's ``quant_pre_process`` first (shape inference and graph
    optimisation such as Conv+BatchNorm folding), which onnxruntime recommends before quantizing.
    Weights are int8 per output channel (symmetric, 7-bit), activations uint8 (asymmetric): "U8S8".
    Measured here (onnxruntime 1.32, InceptionResnetV1): with S8S8 QDQ onnxruntime leaves the
    residual Adds and the 53 convolutions that read them in float (no faster than fp32), while
    U8S8 QDQ fuses into 132 QLinearConv + 21 QLinearAdd and runs about 2.6x faster than fp32.
    """
    if not calibration:
        raise ValueError("static quantization needs at least one calibration input")
    fp32_path, int8_path = Path(fp32_path), Path(int8_path)
    with tempfile.TemporaryDirectory(prefix="ugotme-quant-") as tmp:
        source = fp32_path
        if preprocess:
            source = Path(tmp) / "pre.onnx"
            quant_pre_process(str(fp32_path), str(source), skip_symbolic_shape=False)
        exclude = _nodes_named(source, keep_fp32_prefixes) if keep_fp32_prefixes else None
        quantize_static(
            str(source), str(int8_path), ArrayCalibrationReader(input_name, calibration),
            quant_format=QuantFormat.QDQ, per_channel=per_channel, reduce_range=REDUCE_RANGE,
            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
            calibrate_method=CalibrationMethod.MinMax if percentile is None else CalibrationMethod.Percentile,
            nodes_to_exclude=exclude,
            # No CalibMaxIntermediateOutputs: onnxruntime 1.32's MinMax calibrator drops each full group
            # of that many batches without reading it (collect_data clears before computing), so only
            # the last len % N batches would calibrate. So both calibrators hold every activation.
            extra_options={"ActivationSymmetric": False, "WeightSymmetric": True}
            | ({} if percentile is None else {"CalibPercentile": percentile}))
    log.info("quantized %s -> %s (%.2f MB)", fp32_path.name, int8_path.name,
             int8_path.stat().st_size / 1e6)
    return int8_path


def _nodes_named(path: Path, prefixes: Sequence[str]) -> list[str]:
    import onnx

    names = [n.name for n in onnx.load(str(path), load_external_data=False).graph.node
             if n.name.startswith(tuple(prefixes))]
    if not names:
        raise ValueError(f"no node of {Path(path).name} starts with {list(prefixes)}")
    return names


def median_latency_ms(path: Path, feeds: dict[str, np.ndarray], threads: int,
                      repeats: int = 20, warmup: int = 3) -> float:
    """Median wall time of one ``session.run`` in ms (explicit threads, spinning off)."""
    return paired_latency_ms([path], feeds, threads, rounds=repeats, warmup=warmup)[0]


def session_outputs(path: Path, feeds: dict[str, np.ndarray], threads: int = 1) -> list[np.ndarray]:
    """Outputs of one run (a fresh session; used by gates)."""
    sess: ort.InferenceSession = make_session(Path(path), SessionOptions(intra_op_threads=threads))
    return sess.run(None, feeds)


def paired_latency_ms(paths: Sequence[Path], feeds: dict[str, np.ndarray], threads: int = 1,
                      rounds: int = 15, warmup: int = 2) -> list[float]:
    """Median ms of one run for each file, measured round-robin (one run of each per round) so
    that load from other processes hits all files alike."""
    sessions = [make_session(Path(p), SessionOptions(intra_op_threads=threads)) for p in paths]
    times: list[list[float]] = [[] for _ in sessions]
    for r in range(warmup + rounds):
        for k, sess in enumerate(sessions):
            t0 = time.perf_counter()
            sess.run(None, feeds)
            if r >= warmup:
                times[k].append(time.perf_counter() - t0)
    return [float(np.median(t) * 1e3) for t in times]
