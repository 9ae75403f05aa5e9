"""Text encoder -> ``text_encoder.onnx`` (all token states), with parity gates and an int8 variant.

The graph: input_ids, attention_mask (batch, tokens) int64 -> hidden_states (batch, tokens, hidden)
float32 = the Hugging Face model's ``last_hidden_state``. BERT-type models get zero token_type_ids
inside the wrapper. RoBERTa derives its position ids from input_ids (padding_idx + 1 + cumsum of
non-pad tokens, so real tokens start at 2 and pads sit at position padding_idx); that arithmetic is
traced into the graph, and the gates below run with padding (right and left) to prove it survives.
The fused int8 graph turns the mask into a count of real keys from the left, so it takes right
padding only (what ``runtime.text.prompt.pad_batch`` makes; ``runtime.text.encoder`` refuses other rows).

int8: onnxruntime's transformer optimizer fuses attention and GELU, then dynamic per-channel
int8 (QInt8 weights). The int8 file is kept only if it passes its gate against fp32 on real MELD
text; otherwise the file is deleted and ``GraphSpec.int8_status`` says why.
"""

from __future__ import annotations

import logging
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch import nn

from ugotme.runtime.bundle.manifest import ROLE_TEXT, GateRecord, GraphSpec, graph_signature

from ugotme.export.graphs.onnx_io import (ExportError, cosine_gate, export_onnx, graph_file, max_abs_gate,
                                          relative_max_abs_gate, require, run_onnx)
from ugotme.export.graphs.quantization import median_latency_ms, quantize_dynamic_int8
from ugotme.export.graphs.self_check import attach_self_check

log = logging.getLogger(__name__)

FP32_FILE = "text_encoder.onnx"
INT8_FILE = "text_encoder.int8.onnx"
FP32_TOLERANCE = 1e-4  # max |onnx - torch|: real tokens absolute, all positions relative to max|torch|
# int8 gate vs fp32 on real text, over real tokens (padded states are masked downstream; for the
# reference variant the whole-forward logit gate covers them). Measured on MiniLM-L6 with 32 MELD
# dev texts: per-channel int8 cosine min 0.954 (mean 0.986), max abs 0.84 with max|fp32| 6.2;
# per-tensor int8 falls to cosine 0.80, which this gate rejects. The decisive gate is the argmax
# agreement of VL2E logits (bundle_writer), once the fusion graph exists.
INT8_COSINE_MIN = 0.90
INT8_MAX_ABS_RELATIVE = 0.25  # max |int8 - fp32| over real tokens as a share of max |fp32|
_PROTOBUF_LIMIT = 2 * 1024 ** 3


@dataclass
class Int8Outcome:
    """What happened to the int8 variant (gates are recorded whether it was kept or not)."""

    kept: bool
    status: str
    gates: list[GateRecord] = field(default_factory=list)
    fused: str = ""  # which transformer fusions were applied, in words


class TextEncoderWrapper(nn.Module):
    """(input_ids, attention_mask) (B, T) int64 -> last_hidden_state (B, T, H) float32."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model
        # BERT-type models take token_type_ids; RoBERTa's type vocabulary has one entry (0) too.
        self.with_token_types = getattr(model.config, "type_vocab_size", 0) > 0

    def forward(self, input_ids: torch.Tensor, attention_mask: torch.Tensor) -> torch.Tensor:
        kwargs = {"token_type_ids": torch.zeros_like(input_ids)} if self.with_token_types else {}
        return self.model(input_ids=input_ids, attention_mask=attention_mask, **kwargs).last_hidden_state


def _eager_attention(model: nn.Module) -> None:
    # The explicit matmul/softmax attention exports cleanly and is what the ORT optimizer fuses.
    setter = getattr(model, "set_attn_implementation", None)
    if callable(setter):
        try:
            setter("eager")
            return
        except (ValueError, AttributeError) as exc:
            log.debug("set_attn_implementation(eager) not applied: %s", exc)
    if hasattr(model.config, "_attn_implementation"):
        model.config._attn_implementation = "eager"


def random_batch(vocab_size: int, pad_id: int, *, batch: int = 3, tokens: int = 48,
                 seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Random ids with padding present: row 0 full, row 1 right-padded, row 2 left-padded.

    Returns input_ids, attention_mask (batch, tokens) int64; ids of real tokens avoid ``pad_id``.
    """
    rng = np.random.default_rng(seed)
    low = min(5, vocab_size - 1)
    ids = rng.integers(low, vocab_size, size=(batch, tokens), dtype=np.int64)
    ids[ids == pad_id] = low if low != pad_id else low + 1
    mask = np.ones_like(ids)
    if batch > 1:
        mask[1, tokens * 2 // 3:] = 0
    if batch > 2:
        mask[2, :tokens // 4] = 0  # left padding: RoBERTa's cumsum positions then differ from arange
    ids[mask == 0] = pad_id
    return ids, mask


def real_batch(tokenizer_json: Path, texts: Sequence[str], pad_id: int,
               max_tokens: int) -> tuple[np.ndarray, np.ndarray]:
    """Each text tokenised as one turn with the bundle's tokenizer (bos ... eos), left-truncated to
    ``max_tokens``, right-padded to the longest row. Returns ids, mask (B, T) int64."""
    from tokenizers import Tokenizer

    tok = Tokenizer.from_file(str(tokenizer_json))
    tok.no_padding()
    tok.no_truncation()
    rows = [e.ids[-max_tokens:] for e in tok.encode_batch(list(texts))]
    if not rows:
        raise ExportError("no real texts for the text-encoder gates")
    width = max(len(r) for r in rows)
    ids = np.full((len(rows), width), pad_id, np.int64)
    mask = np.zeros_like(ids)
    for i, r in enumerate(rows):
        ids[i, :len(r)] = r
        mask[i, :len(r)] = 1
    return ids, mask


def torch_states(wrapper: nn.Module, ids: np.ndarray, mask: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return wrapper(torch.from_numpy(ids), torch.from_numpy(mask)).numpy()


def export_text_encoder(model: nn.Module, tokenizer_json: Path, bundle_dir: Path, *, int8: bool,
                        real_texts: Sequence[str], trained: bool, weights_source: str,
                        pad_id: int | None = None, max_tokens: int = 256) -> GraphSpec:
    """Export ``model`` (a Hugging Face encoder, e.g. from AutoModel) to ``bundle_dir/text_encoder.onnx``.

    Gates (recorded in the fp32 GraphFile, all must pass): ONNX vs torch on random ids and on
    ``real_texts`` tokenised with ``tokenizer_json``, both with padding, threshold 1e-4.
    ``pad_id`` defaults to ``model.config.pad_token_id``.
    """
    bundle_dir = Path(bundle_dir)
    model = model.eval()
    _eager_attention(model)
    cfg = model.config
    hidden = int(cfg.hidden_size)
    pad = int(cfg.pad_token_id if pad_id is None else pad_id)
    n_params = sum(p.numel() for p in model.parameters())
    if n_params * 4 >= _PROTOBUF_LIMIT:
        raise ExportError(f"text encoder has {n_params / 1e6:.0f} M parameters: fp32 ONNX would pass the "
                          "2 GB protobuf limit (external data is not supported by the bundle format)")
    wrapper = TextEncoderWrapper(model).eval()
    sig = graph_signature(ROLE_TEXT, text_hidden=hidden)
    example = random_batch(int(cfg.vocab_size), pad, batch=2, tokens=16, seed=1)
    path = export_onnx(wrapper, [torch.from_numpy(a) for a in example], bundle_dir / FP32_FILE, sig)

    rand = random_batch(int(cfg.vocab_size), pad, batch=3, tokens=min(48, max_tokens))
    real = real_batch(tokenizer_json, real_texts, pad, max_tokens)
    gates = []
    for what, (ids, mask) in (("random ids (right+left padding)", rand),
                              (f"{len(real_texts)} real MELD texts via the bundle tokenizer, padded", real)):
        ref = torch_states(wrapper, ids, mask)
        out = run_onnx(path, {"input_ids": ids, "attention_mask": mask})[0]
        gates += parity_gates(out, ref, mask, what)
    require(gates, "text_encoder fp32")
    files = {"fp32": graph_file(bundle_dir, FP32_FILE, "fp32", gates=gates)}
    spec = GraphSpec(inputs=list(sig.inputs), outputs=list(sig.outputs), files=files, trained=trained,
                     weights_source=weights_source,
                     notes=f"{type(model).__name__}, {cfg.num_hidden_layers} layers, hidden {hidden}, "
                           f"{n_params / 1e6:.1f} M parameters; all token states (no pooling)")
    if int8:
        outcome = build_int8(path, bundle_dir / INT8_FILE, num_heads=int(cfg.num_attention_heads),
                             hidden_size=hidden, real=real)
        apply_int8_outcome(spec, bundle_dir, outcome)
        if outcome.kept:
            feeds = self_check_feeds(*real)
            attach_self_check(spec, bundle_dir, feeds, "hidden_states",
                              [("hidden_states int8 vs fp32 per real token", "cosine_min", INT8_COSINE_MIN),
                               ("hidden_states int8 vs fp32 / max|fp32|", "max_abs_diff_relative",
                                INT8_MAX_ABS_RELATIVE)],
                              f"{feeds['input_ids'].shape[0]} real MELD texts, first "
                              f"{feeds['input_ids'].shape[1]} tokens (no padding)")
    return spec


def self_check_feeds(ids: np.ndarray, mask: np.ndarray, rows: int = 4, max_tokens: int = 48
                     ) -> dict[str, np.ndarray]:
    """The longest ``rows`` right-padded rows cut to their common real length (at most
    ``max_tokens``): every position a real token, as the int8 gate measures."""
    lengths = mask.sum(1)
    take = np.sort(np.argsort(-lengths, kind="stable")[:rows])
    n = int(min(int(lengths[take].min()), max_tokens))
    return {"input_ids": ids[take, :n], "attention_mask": mask[take, :n]}


def parity_gates(out: np.ndarray, ref: np.ndarray, mask: np.ndarray, what: str) -> list[GateRecord]:
    """fp32 parity: absolute on real tokens; relative to max|torch| over every position.

    Padded positions carry larger rounding (measured on MiniLM: 5e-6 on real tokens, 1e-4 on pads
    with |states| up to 6); they matter only to the reference variant, whose whole-forward logit
    gate (fusion_export) covers them end to end.
    """
    inputs = f"{what}: shape {tuple(mask.shape)}, {int((mask == 0).sum())} pads"
    real = mask.astype(bool)
    scale = max(1.0, float(np.abs(ref).max()))
    rel = relative_max_abs_gate(f"hidden_states onnx fp32 vs torch, all positions / max|torch|, {what}",
                                out, ref, scale, FP32_TOLERANCE, inputs=inputs + f"; max|torch| {scale:.3g}")
    return [max_abs_gate(f"hidden_states onnx fp32 vs torch, real tokens, {what}", out[real], ref[real],
                         FP32_TOLERANCE, inputs=inputs), rel]


def apply_int8_outcome(spec: GraphSpec, bundle_dir: Path, outcome: Int8Outcome) -> None:
    """Record the int8 variant in ``spec`` if kept; else delete its file and say why."""
    spec.int8_status = outcome.status
    int8_path = Path(bundle_dir) / INT8_FILE
    if outcome.kept:
        spec.files["int8"] = graph_file(bundle_dir, INT8_FILE, "int8", "dynamic-per-channel", outcome.gates)
        if outcome.fused:
            spec.notes += f"; int8 graph: {outcome.fused}"
        return
    spec.files.pop("int8", None)
    int8_path.unlink(missing_ok=True)  # the status string keeps the failing figures


def build_int8(fp32_path: Path, int8_path: Path, *, num_heads: int, hidden_size: int,
               real: tuple[np.ndarray, np.ndarray]) -> Int8Outcome:
    """Transformer fusion (kept only if the fused graph keeps the manifest's names), then dynamic
    per-channel int8, then the accuracy gate on ``real`` (ids, mask). Never raises on a failed gate."""
    fp32_path, int8_path = Path(fp32_path), Path(int8_path)
    with tempfile.TemporaryDirectory(dir=int8_path.parent, prefix=".int8-") as tmp:
        source, fused = _fuse(fp32_path, Path(tmp) / "fused.onnx", num_heads=num_heads, hidden_size=hidden_size)
        try:
            quantize_dynamic_int8(source, int8_path)
        except Exception as exc:  # noqa: BLE001 - onnxruntime's quantizer raises assorted types
            int8_path.unlink(missing_ok=True)
            return Int8Outcome(False, f"rejected: dynamic quantization failed: {exc}", fused=fused)
    log.info("text_encoder int8: %.1f MB (%s)", int8_path.stat().st_size / 1e6, fused or "no fusion")
    ids, mask = real
    feeds = {"input_ids": ids, "attention_mask": mask}
    ref = run_onnx(fp32_path, feeds)[0]
    try:
        out = run_onnx(int8_path, feeds)[0]
    except Exception as exc:  # noqa: BLE001 - the int8 file does not load or run (onnxruntime's own types)
        return Int8Outcome(False, f"rejected: int8 graph does not run: {exc}", fused=fused)
    gates = int8_gates(out, ref, mask, what=f"{len(ids)} real MELD texts")
    ok = all(g.passed for g in gates)
    for g in gates:
        log.info("gate %-6s text_encoder int8: %s %s = %.4g (threshold %.4g)", "PASS" if g.passed else "FAIL",
                 g.name, g.metric, g.value, g.threshold)
    status = "kept" if ok else "rejected: " + "; ".join(
        f"{g.name} {g.metric}={g.value:.4g} vs {g.threshold:.4g}" for g in gates if not g.passed)
    return Int8Outcome(ok, status, gates, fused)


def int8_gates(out: np.ndarray, ref: np.ndarray, mask: np.ndarray, what: str) -> list[GateRecord]:
    """Cosine of every real token's state and max abs deviation there (relative to max |fp32|)."""
    real = mask.astype(bool)
    scale = float(np.abs(ref[real]).max()) or 1.0
    return [
        cosine_gate("hidden_states int8 vs fp32 per real token", out[real], ref[real], INT8_COSINE_MIN,
                    inputs=what),
        max_abs_gate("hidden_states int8 vs fp32, real tokens", out[real], ref[real],
                     INT8_MAX_ABS_RELATIVE * scale,
                     inputs=f"{what}; threshold = {INT8_MAX_ABS_RELATIVE} x max|fp32| ({scale:.3g})"),
    ]


def _fuse(fp32_path: Path, out_path: Path, *, num_heads: int, hidden_size: int) -> tuple[Path, str]:
    """ORT transformer fusion; returns the graph to quantize and what was fused ("" if none kept)."""
    import onnx
    from onnxruntime.transformers.fusion_options import FusionOptions
    from onnxruntime.transformers.optimizer import optimize_model

    options = FusionOptions("bert")
    options.enable_skip_layer_norm = False  # slower than Add + LayerNormalization (sessions.SLOW_FUSIONS)
    try:
        opt = optimize_model(str(fp32_path), model_type="bert", num_heads=num_heads, hidden_size=hidden_size,
                             opt_level=0, optimization_options=options)
    except Exception as exc:  # noqa: BLE001 - the optimizer raises assorted types on graphs it does not know
        log.warning("transformer fusion failed (%s); quantizing the unfused graph", exc)
        return fp32_path, ""
    stats = {k: v for k, v in opt.get_fused_operator_statistics().items() if v}
    opt.save_model_to_file(str(out_path))
    before, after = onnx.load(str(fp32_path), load_external_data=False), onnx.load(str(out_path),
                                                                                  load_external_data=False)
    if _io_signature(before) != _io_signature(after):
        log.warning("transformer fusion changed the graph's inputs/outputs (%s -> %s); not used",
                    _io_signature(before), _io_signature(after))
        return fp32_path, ""
    fused = "ORT transformer fusion " + ", ".join(f"{k} x{v}" for k, v in sorted(stats.items()))
    log.info("text_encoder: %s", fused)
    return out_path, fused


def _io_signature(model) -> tuple:
    def spec(v):
        t = v.type.tensor_type
        return (v.name, t.elem_type, tuple(d.dim_param or d.dim_value for d in t.shape.dim))
    return (tuple(spec(v) for v in model.graph.input), tuple(spec(v) for v in model.graph.output))


def latency_ms(path: Path, *, vocab_size: int, pad_id: int, tokens: Sequence[int] = (64, 128, 256),
               threads: int = 2, repeats: int = 10, warmup: int = 2) -> dict[int, float]:
    """Median latency (ms) of one batch-1 run at each token count (explicit threads, spinning off)."""
    return {n: median_latency_ms(path, _id_feeds(vocab_size, pad_id, n), threads, repeats, warmup)
            for n in tokens}


def _id_feeds(vocab_size: int, pad_id: int, tokens: int) -> dict[str, np.ndarray]:
    ids, mask = random_batch(vocab_size, pad_id, batch=1, tokens=tokens)
    return {"input_ids": ids, "attention_mask": mask}
