"""Export of the vision graphs (MTCNN P/R/O-Net, face encoder) with parity and int8 gates.

Each graph is exported with exactly the names and symbolic axes of
``ugotme.runtime.bundle.manifest.graph_signature(role)``, then checked against its PyTorch module on
random inputs and on real inputs (the astronaut photo: its pyramid levels for P-Net, the real
candidate crops the cascade produces for R-/O-Net, real face crops for the face encoder). fp32
gates must pass (``require``). int8 variants are static QDQ, calibrated on real inputs, and kept
only if their accuracy gate against fp32 passes; otherwise the file is deleted and the
``GraphSpec`` says why.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ugotme.runtime.bundle.manifest import (ROLE_ONET, ROLE_PNET, ROLE_RNET, FacePreprocess, GateRecord, GraphSpec,
                                            graph_signature)

from ugotme.export.graphs.face_calibration import describe as describe_faces
from ugotme.export.graphs.face_calibration import face_inputs
from ugotme.export.models.mtcnn_nets import ONet, PNet, RNet, load_mtcnn_nets, weights_source
from ugotme.export.models.mtcnn_torch import CascadeTrace, TorchMTCNN
from ugotme.export.graphs.onnx_io import ExportError, export_onnx, graph_file, max_abs_gate, require, run_onnx
from ugotme.export.graphs.quantization import paired_latency_ms, quantize_static_qdq, session_outputs
from ugotme.export.graphs.self_check import attach_self_check

log = logging.getLogger(__name__)

FP32_TOL = 1e-4  # max abs difference, ONNX fp32 vs torch
INT8_PROB_TOL = 0.05  # MTCNN int8: max abs face-probability deviation from fp32 on real inputs
INT8_BOX_IOU = 0.9  # MTCNN int8: every fp32 face found again with IoU >= this, no extra faces
INT8_SPEEDUP = 0.9  # MTCNN int8: kept only if its median latency is <= 0.9 x fp32's
SELF_CHECK_PIXELS = 128 * 128  # P-Net self-check sample: one pyramid level at most this large
SELF_CHECK_CROPS = 32  # R-/O-Net self-check sample: this many held-out crops
SELF_CHECK_FACES = 4  # face encoder self-check sample: this many held-out real faces


def graph_name(role: str, precision: str) -> str:
    """Bundle-relative file name of one graph variant."""
    return f"{role}.onnx" if precision == "fp32" else f"{role}.{precision}.onnx"


def astronaut_image() -> np.ndarray:
    """The astronaut photo (512, 512, 3) uint8 RGB from scikit-image (a real face photo)."""
    try:
        from skimage import data
    except ImportError as exc:  # scikit-image is in the test extra; say what to do
        raise ExportError("the real-input gates need scikit-image (skimage.data.astronaut()) "
                          "or an explicit real_image") from exc
    return np.ascontiguousarray(data.astronaut())


# --- gates -----------------------------------------------------------------------------------

def box_agreement_gate(name: str, actual: np.ndarray, expected: np.ndarray, threshold: float,
                       inputs: str) -> GateRecord:
    """Smallest IoU between each expected box and its best match in ``actual``.

    0 when the numbers of boxes differ (a face lost or an extra face is a failure). Boxes (N, 4)
    x1, y1, x2, y2.
    """
    a = np.asarray(actual, np.float64).reshape(-1, 4)
    e = np.asarray(expected, np.float64).reshape(-1, 4)
    if len(a) != len(e):
        value = 0.0
    elif len(e) == 0:
        value = 1.0
    else:
        x1 = np.maximum(e[:, None, 0], a[None, :, 0])
        y1 = np.maximum(e[:, None, 1], a[None, :, 1])
        x2 = np.minimum(e[:, None, 2], a[None, :, 2])
        y2 = np.minimum(e[:, None, 3], a[None, :, 3])
        inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
        area_e = (e[:, 2] - e[:, 0]) * (e[:, 3] - e[:, 1])
        area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
        iou = inter / (area_e[:, None] + area_a[None, :] - inter)
        value = float(iou.max(1).min())
    return GateRecord(name=name, metric="box_iou_min", value=value, threshold=threshold,
                      higher_is_better=True, passed=bool(value >= threshold),
                      inputs=f"{inputs} ({len(e)} faces expected, {len(a)} found)")


def relative_deviation_gate(name: str, actual: np.ndarray, expected: np.ndarray, threshold: float,
                            inputs: str) -> GateRecord:
    """Largest row deviation ||a_i - e_i|| relative to the median distance ||e_i - e_j|| between
    different inputs' expected rows (i < j).

    An absolute cosine says little when the model maps every input to nearly the same vector
    (a randomly initialised encoder does); this says whether quantization moves an embedding by
    a noticeable share of how far different faces are apart. Needs >= 2 rows.
    """
    a = np.asarray(actual, np.float64).reshape(len(actual), -1)
    e = np.asarray(expected, np.float64).reshape(len(expected), -1)
    if len(e) < 2:
        raise ExportError(f"{name}: the relative deviation needs at least 2 inputs")
    dev = float(np.linalg.norm(a - e, axis=1).max())
    i, j = np.triu_indices(len(e), k=1)
    spread = float(np.median(np.linalg.norm(e[i] - e[j], axis=1)))
    value = dev / spread if spread > 0 else float("inf")
    return GateRecord(name=name, metric="deviation_over_spread", value=value, threshold=threshold,
                      higher_is_better=False, passed=bool(value <= threshold),
                      inputs=f"{inputs} (max deviation {dev:.3g}, median distance between inputs {spread:.3g})")


def _parity_gates(path: Path, module: torch.nn.Module, input_name: str, output_names: Sequence[str],
                  x: torch.Tensor, label: str, inputs: str, tol: float = FP32_TOL) -> list[GateRecord]:
    """One max-abs gate per output: ONNX (file at ``path``) vs ``module`` on input ``x``."""
    with torch.no_grad():
        out = module(x)
    expected = [t.numpy() for t in ((out,) if isinstance(out, torch.Tensor) else out)]
    actual = run_onnx(path, {input_name: x.numpy()})
    if len(actual) != len(expected) or any(a.shape != e.shape for a, e in zip(actual, expected)):
        raise ExportError(f"{path.name}: ONNX outputs {[a.shape for a in actual]} differ from torch "
                          f"{[e.shape for e in expected]}")
    return [max_abs_gate(f"{label}: {out} onnx vs torch", a, e, tol, inputs)
            for out, a, e in zip(output_names, actual, expected)]


def _merge_max(gates: list[list[GateRecord]]) -> list[GateRecord]:
    """Per output, the worst gate over several inputs (e.g. all pyramid levels)."""
    return [max(group, key=lambda g: g.value) for group in zip(*gates)]


class OrtNet:
    """An ONNX graph called like the torch net (torch tensors in, tuple of tensors out), so the
    torch cascade can run with an exported graph in place of one of its nets."""

    def __init__(self, path: Path, threads: int = 1) -> None:
        from ugotme.runtime.bundle.sessions import SessionOptions, make_session
        self.session = make_session(Path(path), SessionOptions(intra_op_threads=threads))
        self.input_name = self.session.get_inputs()[0].name

    def __call__(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        outs = self.session.run(None, {self.input_name: x.numpy()})
        return tuple(torch.from_numpy(o) for o in outs)


# --- MTCNN -----------------------------------------------------------------------------------

@dataclass
class _MtcnnGraph:
    role: str
    module: torch.nn.Module
    example: torch.Tensor
    random_inputs: list[torch.Tensor]
    real_inputs: list[torch.Tensor]
    real_label: str
    gates: list[GateRecord] = field(default_factory=list)


def _mtcnn_graphs(nets: tuple[PNet, RNet, ONet], trace: CascadeTrace, seed: int) -> list[_MtcnnGraph]:
    gen = torch.Generator().manual_seed(seed)

    def rand(*shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=gen) * 2 - 1  # normalised pixels lie in [-1, 1)

    if len(trace.rnet_crops) == 0 or len(trace.onet_crops) == 0:
        raise ExportError("the real image gave no R-/O-Net candidate crops; pass a photo with a face")
    pnet, rnet, onet = nets
    return [
        _MtcnnGraph(ROLE_PNET, pnet, rand(1, 3, 64, 80), [rand(1, 3, 45, 61), rand(1, 3, 120, 97)],
                    list(trace.pyramid), f"real pyramid levels ({len(trace.pyramid)})"),
        _MtcnnGraph(ROLE_RNET, rnet, rand(4, 3, 24, 24), [rand(1, 3, 24, 24), rand(37, 3, 24, 24)],
                    [trace.rnet_crops], f"real R-Net candidate crops ({len(trace.rnet_crops)})"),
        _MtcnnGraph(ROLE_ONET, onet, rand(4, 3, 48, 48), [rand(1, 3, 48, 48), rand(9, 3, 48, 48)],
                    [trace.onet_crops], f"real O-Net candidate crops ({len(trace.onet_crops)})"),
    ]


def export_mtcnn(bundle_dir: Path, *, int8: bool = False, real_image: np.ndarray | None = None,
                 nets: tuple[PNet, RNet, ONet] | None = None, seed: int = 0) -> dict[str, GraphSpec]:
    """Export P-, R- and O-Net into ``bundle_dir`` with fp32 parity gates (and int8 if asked).

    ``real_image``: (H, W, 3) uint8 RGB photo with at least one face for the real-input gates and
    int8 calibration; default the astronaut photo. Writes ``mtcnn_pnet.onnx`` (dynamic H, W),
    ``mtcnn_rnet.onnx`` and ``mtcnn_onet.onnx`` (dynamic batch), plus ``*.int8.onnx`` where kept.
    Raises ExportError if an fp32 gate fails.
    """
    bundle_dir = Path(bundle_dir)
    image = astronaut_image() if real_image is None else real_image
    image_desc = "astronaut photo (skimage.data.astronaut)" if real_image is None else \
        f"user photo {image.shape[1]}x{image.shape[0]}"
    nets = nets if nets is not None else load_mtcnn_nets()
    reference = TorchMTCNN(nets)
    trace = reference.trace(image)
    specs: dict[str, GraphSpec] = {}
    paths: dict[str, Path] = {}
    for g in _mtcnn_graphs(nets, trace, seed):
        sig = graph_signature(g.role)
        rel = graph_name(g.role, "fp32")
        path = export_onnx(g.module, [g.example], bundle_dir / rel, sig)
        in_name, out_names = sig.inputs[0].name, [o.name for o in sig.outputs]
        rand_gates = _merge_max([_parity_gates(path, g.module, in_name, out_names, x, "random",
                                               f"uniform [-1, 1) shapes {[tuple(x.shape) for x in g.random_inputs]}")
                                 for x in g.random_inputs])
        real_gates = _merge_max([_parity_gates(path, g.module, in_name, out_names, x, "real",
                                               f"{image_desc}: {g.real_label}")
                                 for x in g.real_inputs])
        gates = rand_gates + real_gates
        require(gates, f"{g.role} fp32")
        paths[g.role] = path
        specs[g.role] = GraphSpec(inputs=list(sig.inputs), outputs=list(sig.outputs),
                                  files={"fp32": graph_file(bundle_dir, rel, "fp32", gates=gates)},
                                  trained=True, weights_source=weights_source())
    if int8:
        _mtcnn_int8(bundle_dir, specs, paths, nets, trace, reference, image, image_desc)
    return specs


def _mtcnn_int8(bundle_dir: Path, specs: dict[str, GraphSpec], paths: dict[str, Path],
                nets: tuple[PNet, RNet, ONet], trace: CascadeTrace, reference: TorchMTCNN,
                image: np.ndarray, image_desc: str) -> None:
    """Static QDQ int8 per MTCNN graph; each kept only if its own gates pass.

    Calibration: the real image's pyramid levels / candidate crops. Gates on a held-out view of
    the same photo (mirrored and scaled to 0.8, so other pyramid levels and other crops): face
    probability deviation per graph, and the whole cascade with only that graph swapped for its
    int8 file against the fp32 torch cascade, on the image and on the held-out view. Plus a
    measured speed gate: int8 must run in <= 0.9 x the fp32 time (1 thread, real input).
    """
    import cv2

    held = np.ascontiguousarray(cv2.resize(image[:, ::-1], None, fx=0.8, fy=0.8,
                                           interpolation=cv2.INTER_AREA))
    held_desc = f"{image_desc}, held out: mirrored, scaled 0.8"
    held_trace = reference.trace(held)
    ref_boxes = {"image": trace.detections.boxes, "held": held_trace.detections.boxes}  # type: ignore[union-attr]
    calib = {ROLE_PNET: [t.numpy() for t in trace.pyramid],
             ROLE_RNET: _chunks(trace.rnet_crops.numpy(), 64),
             ROLE_ONET: _chunks(trace.onet_crops.numpy(), 64)}
    evals = {ROLE_PNET: [t.numpy() for t in held_trace.pyramid],
             ROLE_RNET: _chunks(held_trace.rnet_crops.numpy(), 64),
             ROLE_ONET: _chunks(held_trace.onet_crops.numpy(), 64)}
    for index, role in enumerate((ROLE_PNET, ROLE_RNET, ROLE_ONET)):
        sig = graph_signature(role)
        in_name = sig.inputs[0].name
        rel = graph_name(role, "int8")
        path = quantize_static_qdq(paths[role], bundle_dir / rel, in_name, calib[role])
        specs[role].notes = (f"int8: static QDQ (U8S8, per-channel weights, MinMax) calibrated on "
                             f"{image_desc}: {_calib_desc(role, calib[role])}")
        dev = 0.0
        for x in evals[role]:
            p32 = session_outputs(paths[role], {in_name: x})[-1]
            p8 = session_outputs(path, {in_name: x})[-1]
            dev = max(dev, float(np.abs(p32[:, 1] - p8[:, 1]).max()))
        gates = [GateRecord(name="held-out real: face prob int8 vs fp32", metric="max_abs_diff", value=dev,
                            threshold=INT8_PROB_TOL, higher_is_better=False,
                            passed=dev <= INT8_PROB_TOL, inputs=held_desc)]
        # Speed: int8 only pays if it is faster (PRelu has no int8 kernel, so every PReLU adds
        # a dequantize/quantize pair; on small nets that can cost more than int8 convs save).
        feeds = {in_name: max(calib[role], key=lambda a: a.size)}
        ms32, ms8 = paired_latency_ms([paths[role], path], feeds, threads=1)
        ratio = ms8 / ms32
        gates.append(GateRecord(name="real: latency int8 / fp32, 1 thread", metric="latency_ratio",
                                value=ratio, threshold=INT8_SPEEDUP, higher_is_better=False,
                                passed=ratio <= INT8_SPEEDUP,
                                inputs=f"{image_desc}: input {tuple(feeds[in_name].shape)}, "
                                       f"median fp32 {ms32:.2f} ms, int8 {ms8:.2f} ms"))
        swapped = list(nets)
        swapped[index] = OrtNet(path)  # type: ignore[call-overload]
        cascade = TorchMTCNN(tuple(swapped))  # type: ignore[arg-type]
        for key, img, desc in (("image", image, image_desc), ("held", held, held_desc)):
            label = "real" if key == "image" else "held-out real"
            gates.append(box_agreement_gate(f"{label}: cascade faces with int8 graph vs fp32 torch",
                                            cascade.detect(img)[0], ref_boxes[key], INT8_BOX_IOU, desc))
        _keep_or_reject(specs[role], bundle_dir, rel, gates)
        if "int8" in specs[role].files:
            sample = _mtcnn_sample(role, evals[role])
            attach_self_check(specs[role], bundle_dir, {in_name: sample}, "prob",
                              [("held-out real: face prob int8 vs fp32", "max_abs_diff", INT8_PROB_TOL)],
                              f"{held_desc}: input {tuple(sample.shape)}")


def _mtcnn_sample(role: str, evals: list[np.ndarray]) -> np.ndarray:
    """A small self-check input from a graph's held-out gate inputs: P-Net's largest pyramid level
    of at most ``SELF_CHECK_PIXELS`` (else its smallest), R-/O-Net's first crops."""
    if role == ROLE_PNET:
        small = [a for a in evals if a.shape[2] * a.shape[3] <= SELF_CHECK_PIXELS]
        return max(small, key=lambda a: a.size) if small else min(evals, key=lambda a: a.size)
    return np.concatenate(evals)[:SELF_CHECK_CROPS]


def _calib_desc(role: str, arrays: list[np.ndarray]) -> str:
    if role == ROLE_PNET:
        return f"{len(arrays)} pyramid levels"
    return f"{sum(len(a) for a in arrays)} candidate crops"


def _chunks(arr: np.ndarray, size: int) -> list[np.ndarray]:
    return [arr[i:i + size] for i in range(0, len(arr), size)]


def _keep_or_reject(spec: GraphSpec, bundle_dir: Path, rel: str, gates: list[GateRecord],
                    last_try: bool = True) -> None:
    failed = [g for g in gates if not g.passed]
    for g in gates:
        log.info("gate %-6s %s int8: %s %s = %.4g (threshold %.4g)", "PASS" if g.passed else "FAIL",
                 rel, g.name, g.metric, g.value, g.threshold)
    if failed:
        (Path(bundle_dir) / rel).unlink(missing_ok=True)
        spec.int8_status = "rejected: " + "; ".join(
            f"{g.name} {g.metric}={g.value:.4g} (threshold {g.threshold:.4g})" for g in failed)
        if last_try:
            log.warning("%s: int8 %s; serving fp32", rel, spec.int8_status)
        else:
            log.info("%s: int8 %s; trying the next recipe", rel, spec.int8_status)
        return
    spec.files["int8"] = graph_file(bundle_dir, rel, "int8", quantization="static-qdq", gates=gates)
    spec.int8_status = "kept"


# --- face encoder ----------------------------------------------------------------------------

INT8_FACE_COSINE = 0.98  # face encoder int8: smallest cosine similarity to the fp32 embedding
INT8_FACE_MAX_ABS = 0.05  # face encoder int8: largest embedding element deviation (unit vectors)
INT8_FACE_REL = 0.15  # face encoder int8: deviation at most 15 % of the median distance between inputs
# Recipes (in words, node-name prefixes kept float, activation percentile or None for MinMax),
# tried in order (most int8 first), the first that passes is kept. On the seed-0 random
# BN-re-estimated encoder the second passes: rounding of the stem's activations grows most through
# the network. The third is for encoders whose outliers the percentile clips (a random encoder
# drawn from another generator state fails the second and passes the third; figures per recipe in
# docs/BENCHMARKS_LOG.md).
FACE_INT8_RECIPES: tuple[tuple[str, tuple[str, ...], float | None], ...] = (
    ("every convolution int8, MinMax ranges", (), None),
    ("the six stem convolutions kept float, 99.999th-percentile ranges", ("/conv2d_",), 99.999),
    ("the six stem convolutions, repeat_1 and mixed_6a kept float, MinMax ranges",
     ("/conv2d_", "/repeat_1/", "/mixed_6a/"), None),
)
# Both calibrators keep every activation of every calibration input in memory, so each recipe sees
# at most this many (evenly spaced) inputs; memory and gate figures in docs/BENCHMARKS.md.
CALIB_MAX_INPUTS = 96


def real_face_inputs(image: np.ndarray | None = None, *, count: int = 8, seed: int = 0,
                     detector: TorchMTCNN | None = None, face: FacePreprocess | None = None) -> np.ndarray:
    """Real face-encoder inputs from a photo (default the astronaut): (2 * count - 1, 3, 160, 160)
    float32, as the runtime feeds them under ``face`` (default ``FacePreprocess()``).

    The detected face is cropped ``count`` times with small random shifts and scales (as frames
    of one utterance would), through the runtime's own ``FacePreprocessor``; then the crops k >= 1
    after the runtime's ``NeutralNormaliser`` (neutral: crop 0) are appended (for neutral mode
    "none", ``count - 1`` more crops instead).
    """
    from ugotme.runtime.vision.face_preprocess import FacePreprocessor, NeutralNormaliser

    face = face or FacePreprocess()
    image = astronaut_image() if image is None else image
    boxes = (detector or TorchMTCNN()).detect(image)[0]
    if len(boxes) == 0:
        raise ExportError("no face found in the photo for the face-encoder gates")
    x1, y1, x2, y2 = (float(v) for v in boxes[0])
    rng = np.random.default_rng(seed)
    pre = FacePreprocessor(face)
    plain = face.neutral_normalisation == "none"
    crops = []
    for k in range(2 * count - 1 if plain else count):
        dx, dy = (rng.uniform(-0.08, 0.08, 2) * (x2 - x1)) if k else (0.0, 0.0)
        s = rng.uniform(0.92, 1.1) if k else 1.0
        cx, cy = (x1 + x2) / 2 + dx, (y1 + y2) / 2 + dy
        hw, hh = s * (x2 - x1) / 2, s * (y2 - y1) / 2
        crops.append(pre.preprocess(image, (cx - hw, cy - hh, cx + hw, cy + hh), channel_order="RGB"))
    faces = np.stack(crops)
    if plain:
        return faces
    deltas = NeutralNormaliser(face).apply(faces)
    return np.concatenate([faces, deltas[1:]]).astype(np.float32)


def export_face_encoder(model: torch.nn.Module, bundle_dir: Path, *, int8: bool,
                        calib_faces: np.ndarray | None, real_faces: np.ndarray | None,
                        trained: bool, weights_source: str, measure_speed: bool = False,
                        seed: int = 0, face: FacePreprocess | None = None) -> GraphSpec:
    """Export the face encoder as ``face_encoder.onnx`` (dynamic batch) with parity gates.

    model: (N, 3, 160, 160) float32 in [-2, 2], the bundle's channel order (faces or neutral deltas) -> (N, 512).
    calib_faces: real inputs for int8 calibration; real_faces: real inputs for the gates (keep
    them disjoint from ``calib_faces``). None: the "fit" and "gate" sets of
    ``face_calibration.face_inputs`` (different people) as the bundle's ``face`` preprocessing
    makes them. int8: static QDQ, recipes of ``FACE_INT8_RECIPES`` in order, the first kept that,
    against fp32 on ``real_faces``, has cosine >= 0.98, max abs deviation <= 0.05 and its largest
    embedding deviation <= 15 % of the median distance between different inputs' embeddings (a
    randomly initialised encoder without re-estimated BatchNorm statistics maps all faces to
    nearly one vector, so int8 noise is as large as the signal and int8 is rejected for it).
    measure_speed: put fp32/int8 latencies per face (batch 1 and 8, 1 and 2 threads) into
    ``GraphSpec.notes``.
    """
    from ugotme.runtime.bundle.manifest import ROLE_FACE

    from ugotme.export.graphs.onnx_io import cosine_gate

    bundle_dir = Path(bundle_dir)
    model = model.eval()
    sig = graph_signature(ROLE_FACE)
    in_name = sig.inputs[0].name
    real_desc = f"{len(real_faces)} given real face inputs" if real_faces is not None else describe_faces("gate")
    if real_faces is None:
        real_faces = face_inputs("gate", face, seed=seed)
    gen = torch.Generator().manual_seed(seed)
    example = torch.rand(2, 3, 160, 160, generator=gen) * 2 - 1
    rel = graph_name(ROLE_FACE, "fp32")
    path = export_onnx(model, [example], bundle_dir / rel, sig)
    gates = _merge_max([_parity_gates(path, model, in_name, ["embeddings"],
                                      torch.rand(3, 3, 160, 160, generator=gen) * 2 - 1,
                                      "random", "uniform [-1, 1) batch 3")])
    gates += _parity_gates(path, model, in_name, ["embeddings"], torch.from_numpy(real_faces),
                           "real", real_desc)
    require(gates, "face_encoder fp32")
    spec = GraphSpec(inputs=list(sig.inputs), outputs=list(sig.outputs),
                     files={"fp32": graph_file(bundle_dir, rel, "fp32", gates=gates)},
                     trained=trained, weights_source=weights_source)
    if not int8:
        return spec
    calib_desc = f"{len(calib_faces)} given real face inputs" if calib_faces is not None else describe_faces("fit")
    if calib_faces is None:
        calib_faces = face_inputs("fit", face, seed=seed)
    rel8 = graph_name(ROLE_FACE, "int8")
    e32 = session_outputs(path, {in_name: real_faces})[0]
    for k, (recipe, keep_fp32, percentile) in enumerate(FACE_INT8_RECIPES):  # the first that passes is kept
        calib = calib_faces
        if len(calib) > CALIB_MAX_INPUTS:  # the calibrator holds every activation
            calib = calib[np.linspace(0, len(calib) - 1, CALIB_MAX_INPUTS).round().astype(int)]
        if len(calib) >= 8:  # equal batches (the histogram calibrator needs one shape)
            calib = calib[:len(calib) // 8 * 8]
        path8 = quantize_static_qdq(path, bundle_dir / rel8, in_name, _chunks(calib, 8),
                                    keep_fp32_prefixes=keep_fp32, percentile=percentile)
        e8 = session_outputs(path8, {in_name: real_faces})[0]
        gates8 = [cosine_gate("real: embeddings int8 vs fp32", e8, e32, INT8_FACE_COSINE, real_desc),
                  max_abs_gate("real: embeddings int8 vs fp32", e8, e32, INT8_FACE_MAX_ABS, real_desc),
                  relative_deviation_gate("real: embeddings int8 vs fp32", e8, e32, INT8_FACE_REL, real_desc)]
        spec.notes = (f"int8: static QDQ (U8S8, per-channel weights), {recipe}, calibrated on "
                      f"{len(calib)} inputs of {calib_desc}")
        _keep_or_reject(spec, bundle_dir, rel8, gates8, last_try=k == len(FACE_INT8_RECIPES) - 1)
        if "int8" in spec.files:
            attach_self_check(spec, bundle_dir, {in_name: real_faces[:SELF_CHECK_FACES]}, "embeddings",
                              [("real: embeddings int8 vs fp32", "cosine_min", INT8_FACE_COSINE),
                               ("real: embeddings int8 vs fp32", "max_abs_diff", INT8_FACE_MAX_ABS)],
                              f"{SELF_CHECK_FACES} of {real_desc}")
            break
    if measure_speed:
        spec.notes += "; latency " + "; ".join(f"{k}: {v:.2f} ms/face" for k, v in face_encoder_latency(
            bundle_dir / rel, bundle_dir / rel8 if "int8" in spec.files else None,
            real_faces).items())
    return spec


def face_encoder_latency(fp32_path: Path, int8_path: Path | None, faces: np.ndarray,
                         batches: Sequence[int] = (1, 8), threads: Sequence[int] = (1, 2),
                         repeats: int = 10) -> dict[str, float]:
    """Median ms per face for each precision x batch x intra-op threads (spinning off).

    Configurations are run round-robin (one run each per round) so that load from other
    processes on the host hits all of them alike.
    """
    import time

    from ugotme.runtime.bundle.sessions import SessionOptions, make_session

    files = {"fp32": fp32_path, **({"int8": int8_path} if int8_path is not None else {})}
    runs = {}
    for prec, p in files.items():
        for t in threads:
            sess = make_session(Path(p), SessionOptions(intra_op_threads=t))
            for b in batches:
                x = np.ascontiguousarray(np.resize(faces, (b, *faces.shape[1:])), dtype=np.float32)
                runs[f"{prec} batch {b} threads {t}"] = (sess, {"faces": x}, b)
    times: dict[str, list[float]] = {k: [] for k in runs}
    for round_ in range(repeats + 2):
        for key, (sess, feeds, b) in runs.items():
            t0 = time.perf_counter()
            sess.run(None, feeds)
            if round_ >= 2:  # the first two rounds warm up
                times[key].append((time.perf_counter() - t0) * 1e3 / b)
    return {k: float(np.median(v)) for k, v in times.items()}
