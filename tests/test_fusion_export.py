"""fusion.onnx: head parity, fixed/dynamic axes per mode, the padding quirk, and the whole VL2E
forward rebuilt from ONNX pieces (text, face, fusion) against torch with 0/1/7/100 frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")

from ugotme.export.default_weights import minilm_dir as _minilm_dir  # noqa: E402
from ugotme.export.graphs import fusion as fx  # noqa: E402
from ugotme.export.graphs.onnx_io import ExportError, export_onnx  # noqa: E402
from ugotme.export.graphs.text import export_text_encoder  # noqa: E402
from ugotme.export.graphs.tokenizer import export_tokenizer  # noqa: E402
from ugotme.export.models.vl2e import VL2E, VL2EConfig  # noqa: E402
from ugotme.runtime.bundle.manifest import ROLE_FACE, graph_signature  # noqa: E402
from ugotme.runtime.bundle.sessions import make_session  # noqa: E402
from ugotme.runtime.text.prompt import Tokenizer, Turn, build_input_ids  # noqa: E402

MELD_DIR = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "meld"
# Each test exports a fusion graph and runs its gates over real prompts (well over 30 s in all).
pytestmark = pytest.mark.slow


class TinyFaceEncoder(torch.nn.Module):
    """(N, 3, 160, 160) -> (N, 512) unit vectors: a stand-in with the real interface, cheap to export."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 8, 8, stride=8)
        self.fc = torch.nn.Linear(8 * 20 * 20, 512)

    def forward(self, faces: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.normalize(self.fc(torch.relu(self.conv(faces)).flatten(1)), dim=1)




def _dialogue() -> list[str]:
    if (MELD_DIR / "dev_sent_emo.csv").is_file():
        from ugotme.export.training.meld import read_split

        return [u.text for d in read_split(MELD_DIR, "dev")[:6] for u in d.utterances]
    pytest.skip(f"MELD transcripts not found in {MELD_DIR}")


@pytest.fixture(scope="module")
def pieces(tmp_path_factory):
    """Tokenizer, small random BERT text encoder + tiny face encoder exported, real prompt rows."""
    from transformers import BertConfig

    out = tmp_path_factory.mktemp("fusion")
    rec = export_tokenizer(_minilm_dir(), out)
    text_cfg = rec.text_config(max_tokens=256, hidden_size=32)
    tok = Tokenizer.from_file(out / rec.file, text_cfg)
    turns = _dialogue()
    rows = [build_input_ids(tok, [Turn(t) for t in turns[max(0, i - 8):i]], Turn(turns[i]),
                            text_cfg.deployment_prompt, text_cfg) for i in range(0, 24, 3)]
    hf = BertConfig(vocab_size=rec.vocab_size, hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                    intermediate_size=64, max_position_embeddings=260, pad_token_id=rec.pad_id)
    torch.manual_seed(0)
    cfg = VL2EConfig.for_text_encoder(hf, variant="reference", hidden=48, heads=4, ffn=96)
    models = {}
    for variant in ("reference", "masked"):
        torch.manual_seed(0)
        models[variant] = VL2E(cfg.replace(variant=variant), face_encoder=TinyFaceEncoder()).eval()
    # Same weights for both variants (the parameter layout is shared).
    models["masked"].load_state_dict(models["reference"].state_dict())
    ref = models["reference"]
    export_text_encoder(ref.context_encoder, out / rec.file, out, int8=False, real_texts=turns[:8],
                        trained=False, weights_source="random", pad_id=rec.pad_id)
    export_onnx(ref.vision_encoder, [torch.rand(2, 3, 160, 160)], out / "face_encoder.onnx",
                graph_signature(ROLE_FACE))
    rng = np.random.default_rng(0)
    faces = (rng.random((100, 3, 160, 160), dtype=np.float32) * 2 - 1)
    return out, models, rows, faces


def _export(pieces, variant, padding, sub, **kw):
    out, models, rows, _ = pieces
    folder = out / sub
    folder.mkdir(exist_ok=True)
    spec, fcfg = fx.export_fusion(models[variant], folder, padding=padding, text_file=out / "text_encoder.onnx",
                                  real_rows=rows, trained=False, weights_source="random", **kw)
    return folder, spec, fcfg


def test_reference_exact_has_fixed_axes_and_matches_torch(pieces):
    folder, spec, fcfg = _export(pieces, "reference", "exact", "ref_exact")
    sess = make_session(folder / "fusion.onnx")
    shapes = {i.name: i.shape for i in sess.get_inputs()}
    assert shapes["text_states"] == ["batch", 256, 32] and shapes["face_mask"] == ["batch", 100]
    assert [t.shape for t in spec.inputs][0] == ("batch", 256, 32)
    assert (fcfg.variant, fcfg.padding, fcfg.text_tokens, fcfg.max_frames) == ("reference", "exact", 256, 100)
    gates = spec.files["fp32"].gates
    assert len(gates) == 2 and all(g.passed and g.value < 1e-5 for g in gates)
    assert fcfg.agreement_gates == []


def test_masked_dynamic_is_padding_invariant(pieces):
    folder, spec, fcfg = _export(pieces, "masked", "dynamic", "masked_dyn", int8=True)
    sess = make_session(folder / "fusion.onnx")
    assert sess.get_inputs()[0].shape == ["batch", "tokens", 32]
    names = [g.name for g in fcfg.agreement_gates]
    assert names == ["argmax dynamic vs exact padding", "logits dynamic vs exact padding"]
    assert all(g.passed for g in fcfg.agreement_gates)
    assert fcfg.agreement_gates[1].value <= 1e-5  # masks make padding irrelevant
    # the runtime's pad_faces: real face slots vs the 100 padded slots, through the same graph
    import dataclasses

    from ugotme.runtime.turn.fusion import pad_faces
    out, models, rows, _ = pieces
    states, tmask = fx.text_states_onnx(out / "text_encoder.onnx", rows[:1], models["masked"].config.pad_id, None)
    emb = np.random.default_rng(5).standard_normal((6, models["masked"].config.face_dim)).astype(np.float32)
    emb /= np.linalg.norm(emb, axis=1, keepdims=True)
    logits = {}
    for padding in ("dynamic", "exact"):
        faces, fmask = pad_faces(emb, dataclasses.replace(fcfg, padding=padding))
        assert faces.shape[1] == (6 if padding == "dynamic" else fcfg.max_frames)
        logits[padding] = sess.run(None, {"text_states": states, "text_mask": tmask,
                                          "face_embeddings": faces, "face_mask": fmask})[0]
    assert np.abs(logits["dynamic"] - logits["exact"]).max() <= 1e-5
    assert spec.int8_status == "kept" or spec.int8_status.startswith("rejected: ")
    if spec.int8_status == "kept":
        assert (folder / "fusion.int8.onnx").is_file() and spec.files["int8"].gates
    else:
        assert not (folder / "fusion.int8.onnx").exists()


def test_reference_variant_logits_depend_on_padding(pieces):
    """The reference quirk: dynamic lengths move its logits, so dynamic mode needs a gate."""
    out, models, rows, _ = pieces
    folder, spec, _ = _export(pieces, "masked", "dynamic", "quirk")  # any dynamic-axes graph file
    ref_dyn = out / "ref_dyn"
    ref_dyn.mkdir(exist_ok=True)
    head = models["reference"].fusion().eval()
    sig = fx.fusion_signature(models["reference"], "dynamic")
    feeds = fx.random_feeds(models["reference"], "dynamic", seed=1)
    path = export_onnx(head, [torch.from_numpy(feeds[s.name]) for s in sig.inputs], ref_dyn / "fusion.onnx", sig)
    gates = fx.dynamic_vs_exact_gates(models["reference"], path, out / "text_encoder.onnx", rows)
    assert gates[1].value > 1e-4  # padding changes the reference logits
    gates_masked = fx.dynamic_vs_exact_gates(models["masked"], folder / "fusion.onnx", out / "text_encoder.onnx", rows)
    assert gates_masked[1].value < 1e-4


def test_reference_dynamic_export_fails_when_its_agreement_gate_fails(pieces, monkeypatch):
    monkeypatch.setattr(fx, "DYNAMIC_MAX_LOGIT_DEV", 0.0)
    with pytest.raises(ExportError, match="dynamic vs exact"):
        _export(pieces, "reference", "dynamic", "ref_dyn_fail")


@pytest.mark.parametrize("variant,padding", [("reference", "exact"), ("masked", "dynamic")])
def test_whole_forward_from_onnx_pieces_matches_torch(pieces, variant, padding):
    out, models, rows, faces = pieces
    folder, spec, fcfg = _export(pieces, variant, padding, f"whole_{variant}")
    gates = fx.whole_forward_gates(models[variant], text_file=out / "text_encoder.onnx",
                                   face_file=out / "face_encoder.onnx", fusion_file=folder / "fusion.onnx",
                                   fusion_cfg=fcfg, rows=rows, faces=faces)
    assert [g.metric for g in gates] == ["max_abs_diff", "argmax_agreement"]
    assert all(g.passed for g in gates), [(g.name, g.value) for g in gates]
    assert gates[0].value < 1e-4
    assert "[0, 1, 7, 100]" in gates[0].inputs


def test_whole_forward_gate_catches_a_mismatched_piece(pieces):
    out, models, rows, faces = pieces
    folder, _, fcfg = _export(pieces, "masked", "dynamic", "mismatch")
    other = VL2E(models["masked"].config, face_encoder=TinyFaceEncoder()).eval()  # different weights
    other.context_encoder = models["masked"].context_encoder
    other.vision_encoder = models["masked"].vision_encoder
    gates = fx.whole_forward_gates(other, text_file=out / "text_encoder.onnx", face_file=out / "face_encoder.onnx",
                                   fusion_file=folder / "fusion.onnx", fusion_cfg=fcfg, rows=rows,
                                   faces=faces, frame_counts=(0, 7))
    assert not gates[0].passed
