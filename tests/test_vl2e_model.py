"""VL2E model: reference layout, building blocks against independent oracles, the padding quirk of the
reference variant, padding independence of the masked variant, VL2E == VL2EFusion path, ONNX export."""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.export

torch = pytest.importorskip("torch")
sys.path.insert(0, str(Path(__file__).parent))  # tests/reference_checkpoint.py
pytest.importorskip("transformers")

import torch.nn.functional as F  # noqa: E402
from torch import nn  # noqa: E402

from reference_checkpoint import REFERENCE_TSV, SMALL_ROBERTA, randomize_, read_reference_tsv  # noqa: E402
from ugotme.export.models.vl2e import VL2E, VL2EConfig, VL2EFusion  # noqa: E402
from ugotme.export.models.vl2e_layers import (CrossModalTransformer, SinusoidalPositions,  # noqa: E402
                                       VisionTransformer, _CrossAttention, vision_additive_mask)


class StubFaceEncoder(nn.Module):
    """Cheap stand-in for InceptionResnetV1: (N, 3, 160, 160) -> L2-normalised (N, 512)."""

    def __init__(self) -> None:
        super().__init__()
        self.proj = nn.Linear(3 * 8 * 8, 512)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.proj(F.adaptive_avg_pool2d(x, 8).flatten(1)), dim=-1)


def small_text_config():
    from transformers import RobertaConfig

    return RobertaConfig(**SMALL_ROBERTA)


def small_model(variant: str, seed: int = 0, **sizes) -> VL2E:
    torch.manual_seed(seed)
    sizes = {"hidden": 64, "heads": 4, "ffn": 128, **sizes}
    cfg = VL2EConfig.for_text_encoder(small_text_config(), variant=variant, **sizes)
    model = VL2E(cfg, face_encoder=StubFaceEncoder()).eval()
    with torch.no_grad():
        state = model.state_dict()
        randomize_(state, seed, scale=0.1)  # non-zero biases: padded face slots carry a real bias
    return model


@pytest.fixture(scope="module")
def models() -> dict[str, VL2E]:
    ref = small_model("reference")
    masked = small_model("masked")
    masked.load_state_dict(ref.state_dict())  # same weights, only the masking differs
    return {"reference": ref, "masked": masked}


def make_inputs(real_tokens: list[int], real_frames: list[int], tokens: int, frames: int, seed=1):
    """ids (B, tokens) right-padded with pad id 1, faces (B, frames, 3, 160, 160), mask (B, frames)."""
    gen = torch.Generator().manual_seed(seed)
    b = len(real_tokens)
    ids = torch.full((b, tokens), 1, dtype=torch.long)
    faces = torch.zeros(b, frames, 3, 160, 160)
    mask = torch.zeros(b, frames, dtype=torch.long)
    base_ids = torch.randint(3, 1000, (b, max(real_tokens)), generator=gen)
    base_faces = torch.rand(b, max(max(real_frames), 1), 3, 160, 160, generator=gen) * 2 - 1
    for i, (t, f) in enumerate(zip(real_tokens, real_frames)):
        ids[i, :t] = base_ids[i, :t]
        ids[i, 0] = 0  # <s>
        faces[i, :f] = base_faces[i, :f]
        mask[i, :f] = 1
    return ids, faces, mask


# --- layout -----------------------------------------------------------------------------------

@pytest.mark.skipif(not REFERENCE_TSV.is_file(), reason="shared reference TSV not present")
def test_fusion_and_text_layout_equals_reference_tsv():
    """Paper fusion sizes: every non-encoder key, in order and shape, is the reference checkpoint's;
    text-encoder keys follow the RoBERTa naming of the TSV (2 of its 24 layers, no pooler)."""
    tsv = read_reference_tsv()
    torch.manual_seed(0)
    model = VL2E(VL2EConfig.for_text_encoder(small_text_config()), face_encoder=StubFaceEncoder())
    state = model.state_dict()
    ours = [(k, tuple(v.shape)) for k, v in state.items()
            if not k.startswith(("context_encoder.", "vision_encoder."))]
    theirs = [(k, s) for k, s in tsv.items() if not k.startswith(("context_encoder.", "vision_encoder."))]
    theirs = [(k, (768, 64) if k == "text_linear.weight" else s) for k, s in theirs]
    assert ours == theirs
    text_tsv = [k for k in tsv if k.startswith("context_encoder.") and ".pooler." not in k
                and not any(f".layer.{i}." in k for i in range(2, 24))]
    assert [k for k in state if k.startswith("context_encoder.")] == text_tsv
    assert state["cm_tv_transformer.version"].tolist() == [2.0]
    assert sum(v.numel() for k, v in state.items()
               if not k.startswith(("context_encoder.", "vision_encoder.", "text_linear."))) \
        == sum(math.prod(s) for k, s in tsv.items()
               if not k.startswith(("context_encoder.", "vision_encoder.", "text_linear.")))


def test_config_is_plain_data_and_validated():
    cfg = VL2EConfig.for_text_encoder(small_text_config(), variant="masked")
    data = json.loads(json.dumps(dataclasses.asdict(cfg)))
    back = VL2EConfig.from_dict(data)
    assert back.text_hidden == 64 and back.pad_id == 1 and back.variant == "masked"
    assert back.text_encoder_config["model_type"] == "roberta"
    with pytest.raises(ValueError, match="variant"):
        cfg.replace(variant="fast")
    with pytest.raises(ValueError, match="hidden_size"):
        cfg.replace(text_hidden=32)
    with pytest.raises(ValueError, match="unknown"):
        VL2EConfig.from_dict({**data, "bogus": 1})


def test_fusion_shares_parameters(models):
    model = models["reference"]
    fusion = VL2EFusion(model)
    assert fusion.text_linear.weight is model.text_linear.weight
    assert fusion.cm_tv_transformer is model.cm_tv_transformer


# --- building blocks against oracles -------------------------------------------------------------

def fairseq_positions(tokens: torch.Tensor, dim: int) -> torch.Tensor:
    """Oracle: fairseq's table lookup (padding_idx 0, positions from 1, pad entries -> row 0)."""
    b, t = tokens.shape
    half = dim // 2
    freq = torch.exp(torch.arange(half, dtype=torch.float) * -(math.log(10000) / (half - 1)))
    table = torch.arange(t + 1, dtype=torch.float).unsqueeze(1) * freq.unsqueeze(0)
    table = torch.cat([torch.sin(table), torch.cos(table)], dim=1)
    table[0] = 0
    idx = torch.arange(1, t + 1).expand(b, t) * (tokens != 0).long()
    return table[idx]


def test_sinusoidal_positions_equal_fairseq_table():
    tokens = torch.randn(3, 300)
    tokens[1, 5] = 0.0  # an exact zero in the first channel counts as padding in the reference
    tokens[2, -4:] = 0.0
    ours = SinusoidalPositions(768)(tokens)
    assert torch.allclose(ours, fairseq_positions(tokens, 768), atol=2e-6)
    assert float(ours[1, 5].abs().max()) == 0.0 and float(ours[1, 6].abs().max()) > 0.5


def test_cross_attention_equals_torch_mha():
    torch.manual_seed(0)
    ours = _CrossAttention(64, 4, dropout=0.0).eval()
    with torch.no_grad():
        ours.in_proj_bias.normal_()
    mha = nn.MultiheadAttention(64, 4, batch_first=True).eval()
    mha.load_state_dict({"in_proj_weight": ours.in_proj_weight, "in_proj_bias": ours.in_proj_bias,
                         "out_proj.weight": ours.out_proj.weight, "out_proj.bias": ours.out_proj.bias})
    q, kv = torch.randn(2, 9, 64), torch.randn(2, 13, 64)
    key_mask = torch.ones(2, 13, dtype=torch.long)
    key_mask[0, 7:] = 0
    with torch.no_grad():
        assert torch.allclose(ours(q, kv), mha(q, kv, kv, need_weights=False)[0], atol=1e-5)
        masked = mha(q, kv, kv, key_padding_mask=key_mask == 0, need_weights=False)[0]
        assert torch.allclose(ours(q, kv, key_mask), masked, atol=1e-5)


def test_vision_transformer_equals_post_ln_encoder_layers():
    """Oracle: torch's post-LN TransformerEncoderLayer (erf GELU, eps 1e-12) with the same weights."""
    torch.manual_seed(0)
    ours = VisionTransformer(64, 4, 128, 2, 100, dropout=0.0).eval()
    randomize_(ours.state_dict(), 3, scale=0.1)
    oracle = []
    for layer in ours.layers:
        ref = nn.TransformerEncoderLayer(64, 4, 128, dropout=0.0, activation="gelu",
                                         layer_norm_eps=1e-12, batch_first=True).eval()
        sa, dn = layer.transformer_self_attention.selfatt, layer.transformer_self_attention.dense_norm
        ref.load_state_dict({
            "self_attn.in_proj_weight": torch.cat([sa.query.weight, sa.key.weight, sa.value.weight]),
            "self_attn.in_proj_bias": torch.cat([sa.query.bias, sa.key.bias, sa.value.bias]),
            "self_attn.out_proj.weight": dn.dense.weight, "self_attn.out_proj.bias": dn.dense.bias,
            "linear1.weight": layer.intermediate.dense.weight, "linear1.bias": layer.intermediate.dense.bias,
            "linear2.weight": layer.output.dense.weight, "linear2.bias": layer.output.dense.bias,
            "norm1.weight": dn.LayerNorm.weight, "norm1.bias": dn.LayerNorm.bias,
            "norm2.weight": layer.output.LayerNorm.weight, "norm2.bias": layer.output.LayerNorm.bias})
        oracle.append(ref)
    x = torch.randn(2, 12, 64)
    mask = torch.ones(2, 12, dtype=torch.long)
    mask[1, 4:] = 0
    with torch.no_grad():
        got = ours(x, vision_additive_mask(mask))
        want = x + ours.position_embedding.weight[:12]
        for ref in oracle:
            want = ref(want, src_key_padding_mask=mask == 0)
    real = mask.bool()
    assert torch.allclose(got[real], want[real], atol=2e-5)


def test_cross_modal_transformer_equals_oracle_composition():
    """Oracle in the reference's (T, B, E) layout: scale + table positions, pre-LN with
    layer_norms[0] on query and key/value, torch MHA, GELU FFN, final LayerNorm, k/v not updated."""
    torch.manual_seed(0)
    cm = CrossModalTransformer(64, 4, 128, 2, dropout=0.0).eval()
    randomize_(cm.state_dict(), 4, scale=0.1)
    xq, xkv = torch.randn(2, 10, 64), torch.randn(2, 7, 64)
    with torch.no_grad():
        got = cm(xq, xkv)
        q = (math.sqrt(64) * xq + fairseq_positions(xq[:, :, 0], 64)).transpose(0, 1)
        kv = (math.sqrt(64) * xkv + fairseq_positions(xkv[:, :, 0], 64)).transpose(0, 1)
        for layer in cm.layers:
            mha = nn.MultiheadAttention(64, 4).eval()
            mha.load_state_dict({"in_proj_weight": layer.self_attn.in_proj_weight,
                                 "in_proj_bias": layer.self_attn.in_proj_bias,
                                 "out_proj.weight": layer.self_attn.out_proj.weight,
                                 "out_proj.bias": layer.self_attn.out_proj.bias})
            ln0, ln1 = layer.layer_norms
            k = ln0(kv)
            q = q + mha(ln0(q), k, k, need_weights=False)[0]
            q = q + layer.fc2(F.gelu(layer.fc1(ln1(q))))
        want = cm.layer_norm(q).transpose(0, 1)
    assert torch.allclose(got, want, atol=2e-5)


# --- padding: the reference quirk and the masked variant -----------------------------------------

def test_reference_logits_depend_on_padding_masked_do_not(models):
    real_t, real_f = [30, 17], [5, 2]
    results = {}
    for variant, model in models.items():
        outs = []
        with torch.no_grad():
            for tokens, frames in ((30, 5), (64, 10), (96, 20)):
                outs.append(model(*make_inputs(real_t, real_f, tokens, frames)))
        results[variant] = outs
    ref = results["reference"]
    assert float((ref[1] - ref[2]).abs().max()) > 1e-3  # padding amount changes reference logits
    masked = results["masked"]
    for other in masked[1:]:
        assert torch.allclose(masked[0], other, atol=1e-5)
    # Without padding at all, the two variants compute the same thing.
    with torch.no_grad():
        one_ref = models["reference"](*make_inputs([30], [5], 30, 5))
        one_masked = models["masked"](*make_inputs([30], [5], 30, 5))
    assert torch.allclose(one_ref, one_masked, atol=1e-5)


def test_masked_variant_handles_utterance_without_faces(models):
    with torch.no_grad():
        a = models["masked"](*make_inputs([20], [0], 40, 3))
        b = models["masked"](*make_inputs([20], [0], 40, 50))
    assert torch.isfinite(a).all() and torch.allclose(a, b, atol=1e-5)


# --- the split: VL2E.forward == text encoder + face encoder + fusion ---------------------------

@pytest.mark.parametrize("variant", ["reference", "masked"])
@pytest.mark.parametrize("frames", [3, 100])
def test_forward_equals_fusion_path(models, variant, frames):
    model = models[variant]
    ids, faces, mask = make_inputs([60, 256], [2, 3], 256, frames)
    text_mask = (ids != 1).long()
    with torch.no_grad():
        want = model(ids, faces, mask)
        states = model.text_states(ids, text_mask)
        emb = torch.randn(2, frames, 512) * 10  # garbage in padded slots: the fusion zeroes them
        for i in range(2):
            real = mask[i] > 0
            emb[i, real] = model.face_embeddings(faces[i, real])
        got = VL2EFusion(model)(states, text_mask, emb, mask)
    assert got.shape == (2, 7)
    assert float((got - want).abs().max()) <= 1e-6


def test_forward_rejects_bad_shapes(models):
    with pytest.raises(ValueError, match="expected"):
        models["reference"](torch.ones(2, 5, dtype=torch.long), torch.zeros(2, 3, 160, 160),
                            torch.ones(2, 3, dtype=torch.long))


# --- ONNX ----------------------------------------------------------------------------------------

def _fusion_feeds(b, t, f, real_t, real_f, seed=0):
    rng = np.random.default_rng(seed)
    text_mask = np.zeros((b, t), np.int64)
    face_mask = np.zeros((b, f), np.int64)
    for i in range(b):
        text_mask[i, :real_t[i]] = 1
        face_mask[i, :real_f[i]] = 1
    return {"text_states": rng.standard_normal((b, t, 64)).astype(np.float32),
            "text_mask": text_mask,
            "face_embeddings": rng.standard_normal((b, f, 512)).astype(np.float32),
            "face_mask": face_mask}


@pytest.mark.parametrize("variant", ["reference", "masked"])
def test_fusion_exports_to_onnx_and_matches_torch(models, tmp_path: Path, variant):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    from ugotme.export.graphs.onnx_io import export_onnx, run_onnx
    from ugotme.runtime.bundle.manifest import graph_signature

    fusion = VL2EFusion(models[variant]).eval()
    if variant == "reference":  # exact mode: the fixed shapes of the reference
        sig = graph_signature("fusion", text_hidden=64, text_tokens=256, face_frames=100)
        example = _fusion_feeds(1, 256, 100, [40], [6])
        runs = [_fusion_feeds(2, 256, 100, [256, 12], [100, 0], seed=1)]
    else:
        sig = graph_signature("fusion", text_hidden=64)
        example = _fusion_feeds(1, 20, 7, [20], [7])
        runs = [_fusion_feeds(2, 33, 4, [33, 10], [4, 1], seed=1),
                _fusion_feeds(1, 256, 100, [200], [0], seed=2)]
    path = export_onnx(fusion, [torch.from_numpy(v) for v in example.values()], tmp_path / "fusion.onnx", sig)
    for feeds in runs:
        (logits,) = run_onnx(path, feeds)
        with torch.no_grad():
            want = fusion(*(torch.from_numpy(v) for v in feeds.values())).numpy()
        assert logits.shape == want.shape
        assert float(np.abs(logits - want).max()) <= 1e-5


# --- with the real face encoder --------------------------------------------------------------

def test_real_face_encoder_layout_and_forward():
    pytest.importorskip("ugotme.export.models.inception_resnet_v1")
    torch.manual_seed(0)
    model = VL2E(VL2EConfig.for_text_encoder(small_text_config(), hidden=64, heads=4, ffn=128)).eval()
    if REFERENCE_TSV.is_file():
        tsv = read_reference_tsv()
        want = {k: s for k, s in tsv.items()
                if k.startswith("vision_encoder.") and not k.startswith("vision_encoder.logits.")}
        got = {k: tuple(v.shape) for k, v in model.state_dict().items() if k.startswith("vision_encoder.")}
        assert got == want
    ids, faces, mask = make_inputs([12], [2], 16, 4)
    with torch.no_grad():
        logits = model(ids, faces, mask)
        emb = model.face_embeddings(faces[0, :2])
    assert logits.shape == (1, 7) and torch.isfinite(logits).all()
    assert torch.allclose(emb.norm(dim=-1), torch.ones(2), atol=1e-5)
