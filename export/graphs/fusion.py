"""VL2E fusion head -> ``fusion.onnx``, with parity gates on the head alone and on the whole forward.

Modes (``FusionConfig``):
  reference variant, "exact": fixed axes text_tokens = text_max_tokens (256) and face_frames =
      max_frames (100); the runtime pads to them, which reproduces the reference logits (its
      cross-modal attention has no key-padding mask, so padding changes them).
  reference variant, "dynamic": real lengths (faster); allowed only with an agreement gate against
      exact mode on real inputs, recorded in ``FusionConfig.agreement_gates``; export fails if it does
      not pass.
  masked variant (ours): dynamic axes; key-padding masks make padding irrelevant (a padding-invariance
      gate is recorded too).

A face sequence always has at least one slot: an utterance without faces is one slot with
face_mask 0 (a zero-length axis does not run in torch or onnxruntime).

Gates: the ONNX head vs ``VL2EFusion`` on random inputs and on real text states; and the WHOLE
forward rebuilt from the ONNX pieces (text_encoder -> states, face_encoder -> embeddings, fusion)
against ``VL2E.forward`` in torch, with 0, 1, 7 and 100 face frames and padding present.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

import numpy as np
import onnxruntime as ort
import torch

from ugotme.runtime.bundle.manifest import (ROLE_FUSION, FusionConfig, GateRecord, GraphSignature, GraphSpec,
                                            graph_signature)
from ugotme.runtime.turn.fusion import softmax
from ugotme.runtime.bundle.sessions import SessionOptions, make_session
from ugotme.runtime.text.prompt import pad_batch

from ugotme.export.graphs.onnx_io import (ExportError, agreement_gate, export_onnx, graph_file, max_abs_gate, require,
                                          run_onnx)
from ugotme.export.graphs.quantization import quantize_dynamic_int8
from ugotme.export.graphs.self_check import attach_self_check
from ugotme.export.models.vl2e import VL2E

log = logging.getLogger(__name__)

FP32_FILE = "fusion.onnx"
INT8_FILE = "fusion.int8.onnx"
PADDINGS: tuple[str, ...] = ("exact", "dynamic")
LOGIT_TOLERANCE = 1e-4  # fp32 ONNX vs torch, max abs logit difference
FRAME_COUNTS: tuple[int, ...] = (0, 1, 7, 100)  # whole-forward gate: short sequences and padding
REAL_HEAD_ROWS = 8  # real prompts for the head-alone gate (the agreement/int8 gates use them all)
# Reference variant, dynamic vs exact padding on real inputs: the padding quirk moves logits by up
# to ~1e-2 in trained models; the argmax must agree almost everywhere.
DYNAMIC_AGREEMENT_MIN = 0.95
DYNAMIC_MAX_LOGIT_DEV = 0.05
# int8 (text encoder or fusion) vs fp32 on real inputs: argmax of the head's logits and its 7
# probabilities (what a reply carries). Measured on the default bundle (MiniLM int8, untrained head,
# 24 prompts): agreement 23/24, max logit deviation 0.24; untrained heads have near ties, trained
# ones agree more.
INT8_AGREEMENT_MIN = 0.95
INT8_MAX_PROB_DEV = 0.1
SELF_CHECK_ROWS = 2  # rows of the int8 gate's inputs kept as the fusion's self-check sample


def fusion_signature(vl2e: VL2E, padding: str) -> GraphSignature:
    """Fixed 256/100 axes for the reference variant in exact mode, symbolic otherwise."""
    c = vl2e.config
    if padding not in PADDINGS:
        raise ExportError(f"padding {padding!r} not in {PADDINGS}")
    if c.variant == "reference" and padding == "exact":
        return graph_signature(ROLE_FUSION, text_hidden=c.text_hidden, face_dim=c.face_dim,
                               text_tokens=c.text_max_tokens, face_frames=c.max_frames)
    return graph_signature(ROLE_FUSION, text_hidden=c.text_hidden, face_dim=c.face_dim)


def _feeds(states: np.ndarray, text_mask: np.ndarray, faces: np.ndarray, face_mask: np.ndarray
           ) -> dict[str, np.ndarray]:
    return {"text_states": states.astype(np.float32), "text_mask": text_mask.astype(np.int64),
            "face_embeddings": faces.astype(np.float32), "face_mask": face_mask.astype(np.int64)}


def _torch_head(vl2e: VL2E, feeds: dict[str, np.ndarray]) -> np.ndarray:
    head = vl2e.fusion().eval()
    with torch.no_grad():
        return head(*(torch.from_numpy(feeds[k]) for k in
                      ("text_states", "text_mask", "face_embeddings", "face_mask"))).numpy()


def unit_embeddings(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Random L2-normalised embeddings (like the face encoder's output), float32."""
    x = rng.standard_normal(shape).astype(np.float32)
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def frame_mask(counts: Sequence[int], slots: int) -> np.ndarray:
    """(B, slots) int64 with the first counts[i] entries of row i set."""
    mask = np.zeros((len(counts), slots), np.int64)
    for i, n in enumerate(counts):
        mask[i, :n] = 1
    return mask


def random_feeds(vl2e: VL2E, padding: str, seed: int = 0) -> dict[str, np.ndarray]:
    """Three rows with text padding and 0 / some / all face frames."""
    c = vl2e.config
    rng = np.random.default_rng(seed)
    exact = c.variant == "reference" and padding == "exact"
    tokens, slots = (c.text_max_tokens, c.max_frames) if exact else (24, 9)
    text_mask = np.ones((3, tokens), np.int64)
    text_mask[1, tokens // 2:] = 0
    text_mask[2, tokens - 3:] = 0
    states = rng.standard_normal((3, tokens, c.text_hidden)).astype(np.float32)
    return _feeds(states, text_mask, unit_embeddings(rng, (3, slots, c.face_dim)),
                  frame_mask([0, min(5, slots), slots], slots))


def _session(path: Path) -> ort.InferenceSession:
    """One session per graph and gate function (creating one per run costs seconds on big graphs)."""
    return make_session(Path(path), SessionOptions(intra_op_threads=2))


def _run(graph: Path | ort.InferenceSession, feeds: dict[str, np.ndarray]) -> np.ndarray:
    sess = graph if isinstance(graph, ort.InferenceSession) else _session(graph)
    return sess.run(None, feeds)[0]


def text_states_onnx(text_file: Path | ort.InferenceSession, rows: Sequence[np.ndarray], pad_id: int,
                     pad_to: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Token rows -> (states (B, T, H), mask (B, T)) through the exported text encoder."""
    ids, mask = pad_batch(list(rows), pad_to, pad_id)
    return _run(text_file, {"input_ids": ids, "attention_mask": mask}), mask


def export_fusion(vl2e: VL2E, bundle_dir: Path, *, padding: str, int8: bool = False,
                  text_file: Path | None = None, real_rows: Sequence[np.ndarray] = (),
                  trained: bool = False, weights_source: str = "") -> tuple[GraphSpec, FusionConfig]:
    """Export the head of ``vl2e`` to ``bundle_dir/fusion.onnx`` and gate it.

    ``real_rows``: token-id rows (unpadded, from ``runtime.text.prompt.build_input_ids``) of real MELD
    turns; with ``text_file`` (the exported text encoder) they give the real-text-state gates, the
    dynamic-vs-exact agreement gate and the int8 gate.
    """
    vl2e = vl2e.eval()
    c = vl2e.config
    bundle_dir = Path(bundle_dir)
    sig = fusion_signature(vl2e, padding)
    head = vl2e.fusion().eval()
    example = random_feeds(vl2e, padding, seed=1)
    path = export_onnx(head, [torch.from_numpy(example[s.name]) for s in sig.inputs],
                       bundle_dir / FP32_FILE, sig)
    gates: list[GateRecord] = []
    rand = random_feeds(vl2e, padding)
    gates.append(max_abs_gate("logits onnx fp32 vs torch head", run_onnx(path, rand)[0],
                              _torch_head(vl2e, rand), LOGIT_TOLERANCE,
                              inputs=f"random states/embeddings, text and frame padding, shapes "
                                     f"{rand['text_states'].shape}/{rand['face_embeddings'].shape}"))
    exact = c.variant == "reference" and padding == "exact"
    real = None
    if text_file is not None and real_rows:
        head_rows = list(real_rows)[:REAL_HEAD_ROWS]
        states, mask = text_states_onnx(text_file, head_rows, c.pad_id, c.text_max_tokens if exact else None)
        slots = c.max_frames if exact else 7
        rng = np.random.default_rng(2)
        counts = [(i * 3) % (slots + 1) for i in range(len(states))]
        real = _feeds(states, mask, unit_embeddings(rng, (len(states), slots, c.face_dim)),
                      frame_mask(counts, slots))
        gates.append(max_abs_gate("logits onnx fp32 vs torch head, real text states", run_onnx(path, real)[0],
                                  _torch_head(vl2e, real), LOGIT_TOLERANCE,
                                  inputs=f"{len(head_rows)} real MELD prompts through text_encoder.onnx, "
                                         f"padded to {states.shape[1]}; random unit face embeddings"))
    require(gates, "fusion fp32")
    fcfg = FusionConfig(variant=c.variant, padding=padding, text_tokens=c.text_max_tokens,
                        max_frames=c.max_frames, hidden_size=c.hidden)
    if padding == "dynamic":
        if text_file is None or not real_rows:
            raise ExportError("dynamic padding needs real inputs for its agreement gate against exact mode")
        fcfg.agreement_gates = dynamic_vs_exact_gates(vl2e, path, text_file, real_rows)
        if c.variant == "reference":
            require(fcfg.agreement_gates, "fusion dynamic vs exact (reference variant)")
    spec = GraphSpec(inputs=list(sig.inputs), outputs=list(sig.outputs),
                     files={"fp32": graph_file(bundle_dir, FP32_FILE, "fp32", gates=gates)},
                     trained=trained, weights_source=weights_source,
                     notes=f"VL2E {c.variant} head, {padding} padding, hidden {c.hidden}, heads {c.heads}, "
                           f"ffn {c.ffn}, {c.vision_layers}+{c.cross_layers} layers; face_frames >= 1 "
                           f"(no faces = one slot with face_mask 0)")
    if int8:
        if real is None:
            spec.int8_status = "rejected: no real inputs for the int8 gate"
        else:
            _fusion_int8(spec, bundle_dir, path, real)
    return spec, fcfg


def dynamic_vs_exact_gates(vl2e: VL2E, dynamic_file: Path, text_file: Path,
                           rows: Sequence[np.ndarray]) -> list[GateRecord]:
    """Logits with real lengths (dynamic graph) vs padded to text_max_tokens / max_frames (torch).

    Real MELD prompts; each row has a different number of random unit face embeddings (1..7).
    """
    c = vl2e.config
    rng = np.random.default_rng(3)
    counts = [1 + (i % 7) for i in range(len(rows))]
    embeddings = unit_embeddings(rng, (len(rows), c.max_frames, c.face_dim))
    text, fusion = _session(text_file), _session(dynamic_file)
    dyn = []
    for i, row in enumerate(rows):
        states, mask = text_states_onnx(text, [row], c.pad_id, None)
        n = counts[i]
        dyn.append(_run(fusion, _feeds(states, mask, embeddings[i:i + 1, :n], frame_mask([n], n))))
    states, mask = text_states_onnx(text, rows, c.pad_id, c.text_max_tokens)
    ref = _torch_head(vl2e, _feeds(states, mask, embeddings, frame_mask(counts, c.max_frames)))
    dyn_logits = np.concatenate(dyn)
    what = (f"{len(rows)} real MELD prompts, 1-7 random unit face embeddings each; dynamic = real "
            f"lengths, exact = padded to {c.text_max_tokens} tokens / {c.max_frames} frames (torch)")
    return [agreement_gate("argmax dynamic vs exact padding", dyn_logits, ref, DYNAMIC_AGREEMENT_MIN, what),
            max_abs_gate("logits dynamic vs exact padding", dyn_logits, ref, DYNAMIC_MAX_LOGIT_DEV, what)]


def _fusion_int8(spec: GraphSpec, bundle_dir: Path, fp32_file: Path, real: dict[str, np.ndarray]) -> None:
    out = Path(bundle_dir) / INT8_FILE
    try:
        quantize_dynamic_int8(fp32_file, out)
        got = run_onnx(out, real)[0]
    except Exception as exc:  # noqa: BLE001 - onnxruntime's quantizer raises assorted types
        out.unlink(missing_ok=True)
        spec.int8_status = f"rejected: dynamic quantization failed: {exc}"
        return
    ref = run_onnx(fp32_file, real)[0]
    what = "real MELD text states, random unit face embeddings"
    gates = [agreement_gate("argmax fusion int8 vs fp32", got, ref, INT8_AGREEMENT_MIN, what),
             prob_gate("probabilities fusion int8 vs fp32", got, ref, INT8_MAX_PROB_DEV, what)]
    keep_or_reject_int8(spec, bundle_dir, INT8_FILE, gates, "dynamic-per-channel")
    if "int8" in spec.files:
        rows = min(SELF_CHECK_ROWS, len(real["text_states"]))
        attach_self_check(spec, bundle_dir, {k: v[:rows] for k, v in real.items()}, "logits",
                          [("probabilities fusion int8 vs fp32", "max_abs_prob_diff", INT8_MAX_PROB_DEV)],
                          f"{rows} rows of: {what}")


def keep_or_reject_int8(spec: GraphSpec, bundle_dir: Path, rel: str, gates: list[GateRecord],
                        quantization: str) -> None:
    """Keep the int8 file if every gate passed; else delete it and record why."""
    for g in gates:
        log.info("gate %-6s %s: %s %s = %.4g (threshold %.4g)", "PASS" if g.passed else "FAIL", rel,
                 g.name, g.metric, g.value, g.threshold)
    failed = [g for g in gates if not g.passed]
    if failed:
        dropped = spec.files.pop("int8", None)
        for path in (dropped.paths() if dropped is not None else {rel: ""}):  # its self-check sample too
            (Path(bundle_dir) / path).unlink(missing_ok=True)
        spec.int8_status = "rejected: " + "; ".join(
            f"{g.name} {g.metric}={g.value:.4g} vs {g.threshold:.4g}" for g in failed)
        return
    if "int8" in spec.files:  # already kept (e.g. by its own hidden-state gate): add these gates
        spec.files["int8"].gates.extend(gates)
    else:
        spec.files["int8"] = graph_file(bundle_dir, rel, "int8", quantization, gates)
    spec.int8_status = "kept"


def text_int8_logit_gates(vl2e: VL2E, fusion_file: Path, text_fp32: Path, text_int8: Path,
                          rows: Sequence[np.ndarray], padding: str) -> list[GateRecord]:
    """Argmax agreement and max deviation of the fusion logits: int8 vs fp32 text states."""
    c = vl2e.config
    exact = c.variant == "reference" and padding == "exact"
    pad_to = c.text_max_tokens if exact else None
    s32, mask = text_states_onnx(text_fp32, rows, c.pad_id, pad_to)
    s8, _ = text_states_onnx(text_int8, rows, c.pad_id, pad_to)
    slots = c.max_frames if exact else 7
    rng = np.random.default_rng(4)
    faces = unit_embeddings(rng, (len(rows), slots, c.face_dim))
    fmask = frame_mask([(i % slots) + 1 for i in range(len(rows))], slots)
    ref = run_onnx(fusion_file, _feeds(s32, mask, faces, fmask))[0]
    got = run_onnx(fusion_file, _feeds(s8, mask, faces, fmask))[0]
    what = f"{len(rows)} real MELD prompts; fusion fp32 on int8 vs fp32 text states; random unit faces"
    return [agreement_gate("argmax VL2E logits, text int8 vs fp32", got, ref, INT8_AGREEMENT_MIN, what),
            prob_gate("VL2E probabilities, text int8 vs fp32", got, ref, INT8_MAX_PROB_DEV, what)]


def prob_gate(name: str, got: np.ndarray, ref: np.ndarray, threshold: float, inputs: str) -> GateRecord:
    """Max abs deviation of the softmax probabilities (metric ``max_abs_prob_diff``)."""
    gate = max_abs_gate(name, softmax(got), softmax(ref), threshold, inputs)
    gate.metric = "max_abs_prob_diff"
    return gate


def whole_forward_gates(vl2e: VL2E, *, text_file: Path, face_file: Path, fusion_file: Path,
                        fusion_cfg: FusionConfig, rows: Sequence[np.ndarray], faces: np.ndarray,
                        frame_counts: Sequence[int] = FRAME_COUNTS,
                        tolerance: float = LOGIT_TOLERANCE) -> list[GateRecord]:
    """The whole VL2E forward from the ONNX pieces vs ``VL2E.forward`` in torch (logits).

    rows: token-id rows of real prompts (one per frame count, reused cyclically); faces
    (N, 3, 160, 160) float32 in [-1, 1] with N >= max(frame_counts). Row i gets the first
    frame_counts[i] faces. Checked batched (padding present, as the mode pads) and, in dynamic mode,
    each shorter row alone at its own length.
    """
    c = vl2e.config
    counts = list(frame_counts)
    if len(faces) < max(counts):
        raise ExportError(f"whole-forward gate needs {max(counts)} faces, got {len(faces)}")
    rows = [rows[i % len(rows)] for i in range(len(counts))]
    exact = fusion_cfg.padding == "exact"
    gates = []
    batches = [(list(range(len(counts))), "batched")]
    if not exact:  # short sequences at their own length (the longest is covered batched)
        batches += [([i], f"alone ({counts[i]} frames)") for i in range(len(counts)) if counts[i] < max(counts)]
    all_onnx, all_torch = [], []
    text, face, fusion = _session(text_file), _session(face_file), _session(fusion_file)
    for idx, label in batches:
        sub_rows = [rows[i] for i in idx]
        sub_counts = [counts[i] for i in idx]
        ids, _ = pad_batch(sub_rows, c.text_max_tokens if exact else None, c.pad_id)
        slots = c.max_frames if exact else max(1, max(sub_counts))
        fmask = frame_mask(sub_counts, slots)
        vision = np.zeros((len(idx), slots, *faces.shape[1:]), np.float32)
        for j, n in enumerate(sub_counts):
            vision[j, :n] = faces[:n]
        with torch.no_grad():
            ref = vl2e(torch.from_numpy(ids), torch.from_numpy(vision), torch.from_numpy(fmask)).numpy()
        tmask = (ids != c.pad_id).astype(np.int64)
        states = _run(text, {"input_ids": ids, "attention_mask": tmask})
        emb = np.zeros((len(idx), slots, c.face_dim), np.float32)
        real = fmask.astype(bool)
        if real.any():
            emb[real] = _run(face, {"faces": vision[real]})
        got = _run(fusion, _feeds(states, tmask, emb, fmask))
        all_onnx.append(got)
        all_torch.append(ref)
        log.debug("whole forward %s: max |onnx - torch| %.3g", label, float(np.abs(got - ref).max()))
    got, ref = np.concatenate(all_onnx), np.concatenate(all_torch)
    what = (f"{len(counts)} real MELD prompts with {counts} face frames (real face crops), "
            f"{fusion_cfg.padding} padding; " + ", ".join(label for _, label in batches))
    gates.append(max_abs_gate("whole VL2E forward: ONNX pieces vs torch VL2E.forward", got, ref, tolerance, what))
    gates.append(agreement_gate("whole VL2E forward argmax: ONNX pieces vs torch", got, ref, 1.0, what))
    return gates

