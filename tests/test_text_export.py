"""text_encoder.onnx: parity with torch (padding, RoBERTa positions), int8 keep/reject, names."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")

from ugotme.export.default_weights import minilm_dir  # noqa: E402
from ugotme.export.graphs import text as tx  # noqa: E402
from ugotme.export.graphs.onnx_io import ExportError, run_onnx  # noqa: E402
from ugotme.export.graphs.tokenizer import export_tokenizer, meld_texts  # noqa: E402
from ugotme.runtime.bundle.manifest import ROLE_TEXT, graph_signature  # noqa: E402
from ugotme.runtime.bundle.sessions import make_session  # noqa: E402

MELD_DIR = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "meld"




def real_texts(n: int = 16) -> list[str]:
    if not (MELD_DIR / "dev_sent_emo.csv").is_file():
        pytest.skip(f"MELD transcripts not found in {MELD_DIR}")
    return meld_texts(MELD_DIR, "dev")[:n]


@pytest.fixture(scope="module")
def minilm_export(tmp_path_factory):
    from transformers import AutoModel

    out = tmp_path_factory.mktemp("text")
    rec = export_tokenizer(minilm_dir(), out)
    model = AutoModel.from_pretrained(str(minilm_dir()), local_files_only=True).eval()
    spec = tx.export_text_encoder(model, out / rec.file, out, int8=True, real_texts=real_texts(),
                                  trained=True, weights_source="all-MiniLM-L6-v2", pad_id=rec.pad_id)
    return out, rec, model, spec


@pytest.fixture(scope="module")
def small_roberta():
    from transformers import AutoModel, RobertaConfig

    torch.manual_seed(0)
    cfg = RobertaConfig(vocab_size=300, hidden_size=32, num_hidden_layers=2, num_attention_heads=2,
                        intermediate_size=64, max_position_embeddings=80, pad_token_id=1, type_vocab_size=1)
    return AutoModel.from_config(cfg, attn_implementation="eager", add_pooling_layer=False).eval()


@pytest.mark.slow  # shares the MiniLM fp32+int8 export (~30 s on 2 idle cores)
def test_minilm_graph_matches_manifest_and_gates_pass(minilm_export):
    out, _, _, spec = minilm_export
    sig = graph_signature(ROLE_TEXT, text_hidden=384)
    sess = make_session(out / "text_encoder.onnx")
    assert [i.name for i in sess.get_inputs()] == [t.name for t in sig.inputs]
    assert [o.name for o in sess.get_outputs()] == ["hidden_states"]
    assert sess.get_inputs()[0].shape == ["batch", "tokens"]
    gates = spec.files["fp32"].gates
    assert len(gates) == 4 and all(g.passed for g in gates)
    assert any("real MELD" in g.name for g in gates) and any("random" in g.name for g in gates)
    assert max(g.value for g in gates if g.metric == "max_abs_diff") < 1e-4


@pytest.mark.slow  # shares the MiniLM fp32+int8 export (~30 s on 2 idle cores)
def test_minilm_onnx_matches_torch_with_padding_at_another_shape(minilm_export):
    out, rec, model, _ = minilm_export
    ids, mask = tx.real_batch(out / rec.file, real_texts(5)[::-1], rec.pad_id, 256)
    assert (mask == 0).any()  # padding present
    ref = tx.torch_states(tx.TextEncoderWrapper(model), ids, mask)
    got = run_onnx(out / "text_encoder.onnx", {"input_ids": ids, "attention_mask": mask})[0]
    assert got.shape == (5, ids.shape[1], 384)
    assert np.abs(got - ref)[mask == 1].max() < 1e-4


@pytest.mark.slow  # shares the MiniLM fp32+int8 export (~30 s on 2 idle cores)
def test_minilm_int8_kept_with_recorded_gates_and_same_names(minilm_export):
    out, rec, _, spec = minilm_export
    assert spec.int8_status == "kept", spec.int8_status
    f = spec.files["int8"]
    assert f.quantization == "dynamic-per-channel" and (out / f.file).is_file()
    assert f.size_bytes < spec.files["fp32"].size_bytes / 3
    assert {g.metric for g in f.gates} == {"cosine_min", "max_abs_diff"} and all(g.passed for g in f.gates)
    assert "Attention" in spec.notes  # the transformer fusion was applied and kept
    sess = make_session(out / f.file)
    assert [i.name for i in sess.get_inputs()] == ["input_ids", "attention_mask"]


@pytest.mark.slow  # shares the MiniLM fp32+int8 export (~30 s on 2 idle cores)
def test_int8_rejected_deletes_file_and_says_why(minilm_export, tmp_path, monkeypatch):
    out, rec, _, _ = minilm_export
    import shutil

    shutil.copy(out / "text_encoder.onnx", tmp_path / "text_encoder.onnx")
    real = tx.real_batch(out / rec.file, real_texts(4), rec.pad_id, 256)
    monkeypatch.setattr(tx, "INT8_COSINE_MIN", 0.99999)  # no int8 graph reaches this
    outcome = tx.build_int8(tmp_path / "text_encoder.onnx", tmp_path / tx.INT8_FILE, num_heads=12,
                            hidden_size=384, real=real)
    assert not outcome.kept and outcome.status.startswith("rejected: ") and "cosine" in outcome.status
    from ugotme.export.graphs.onnx_io import graph_file
    from ugotme.runtime.bundle.manifest import GraphSpec

    spec = GraphSpec(inputs=[], outputs=[], files={"fp32": graph_file(tmp_path, "text_encoder.onnx", "fp32")},
                     trained=True, weights_source="x")
    tx.apply_int8_outcome(spec, tmp_path, outcome)
    assert "int8" not in spec.files and not (tmp_path / tx.INT8_FILE).exists()
    assert spec.int8_status == outcome.status


def test_roberta_positions_from_ids_survive_export_with_left_and_right_padding(small_roberta, tmp_path):
    wrapper = tx.TextEncoderWrapper(small_roberta).eval()
    ex = [torch.from_numpy(a) for a in tx.random_batch(300, 1, batch=2, tokens=8, seed=1)]
    from ugotme.export.graphs.onnx_io import export_onnx

    path = export_onnx(wrapper, ex, tmp_path / "t.onnx", graph_signature(ROLE_TEXT, text_hidden=32))
    ids, mask = tx.random_batch(300, 1, batch=3, tokens=20)
    assert mask[2, 0] == 0 and mask[1, -1] == 0  # left- and right-padded rows
    ref = tx.torch_states(wrapper, ids, mask)
    got = run_onnx(path, {"input_ids": ids, "attention_mask": mask})[0]
    assert np.abs(got - ref).max() < 1e-5
    # The check is sensitive: plain arange positions (what a wrong export would bake in) differ
    # on the left-padded row, so a graph that matched only those would fail above.
    with torch.no_grad():
        naive = small_roberta(input_ids=torch.from_numpy(ids), attention_mask=torch.from_numpy(mask),
                              position_ids=torch.arange(2, 22).expand(3, -1)).last_hidden_state.numpy()
    assert np.abs(naive[2] - ref[2])[mask[2] == 1].max() > 1e-3
    assert np.abs(naive[0] - ref[0]).max() < 1e-6  # unpadded row: the same positions 2..21


def test_text_export_refuses_models_past_the_protobuf_limit(small_roberta, tmp_path, monkeypatch):
    monkeypatch.setattr(tx, "_PROTOBUF_LIMIT", 1000)
    with pytest.raises(ExportError, match="protobuf"):
        tx.export_text_encoder(small_roberta, tmp_path / "tokenizer.json", tmp_path, int8=False,
                               real_texts=["hi"], trained=False, weights_source="random")


@pytest.mark.slow  # shares the MiniLM fp32+int8 export (~30 s on 2 idle cores)
def test_latency_helper_reports_each_token_count(minilm_export):
    out, rec, _, _ = minilm_export
    ms = tx.latency_ms(out / "text_encoder.onnx", vocab_size=rec.vocab_size, pad_id=rec.pad_id,
                       tokens=(8, 16), repeats=2, warmup=1)
    assert set(ms) == {8, 16} and all(v > 0 for v in ms.values())
