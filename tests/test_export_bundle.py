"""`ugotme export`: the default bundle (built once per session), bad inputs, and a reference-format
checkpoint exported in exact mode and checked against the torch reference forward."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")

from ugotme.cli import main as ugotme_main  # noqa: E402
from ugotme.export.graphs import bundle_writer as bw  # noqa: E402
from ugotme.export.models.checkpoint import CheckpointError  # noqa: E402
from ugotme.runtime.bundle.loader import BundleOptions, open_bundle  # noqa: E402
from ugotme.runtime.errors import ManifestError  # noqa: E402
from ugotme.runtime.bundle.manifest import (DEFAULT_WEIGHTS_KEY, GRAPH_ROLES, LABELS, Manifest, sha256_file,  # noqa: E402
                                     verify_hashes)

REPO = Path(__file__).resolve().parents[1]
MELD_DIR = REPO / ".." / "shared" / "data" / "meld"


def _meld() -> Path:
    if not (MELD_DIR / "train_sent_emo.csv").is_file():
        pytest.skip(f"MELD transcripts not found in {MELD_DIR}")
    return MELD_DIR.resolve()


# --- the default bundle -------------------------------------------------------------------------

@pytest.mark.slow
def test_default_bundle_manifest(default_bundle):
    m = Manifest.load(default_bundle)
    assert m.labels == list(LABELS) and set(m.graphs) == set(GRAPH_ROLES)
    stamped = {DEFAULT_WEIGHTS_KEY} if bw.default_weights() is not None else set()
    assert set(m.exporter_versions) == {"torch", "onnx", "onnxruntime", "transformers", "tokenizers",
                                        "numpy", "ugotme"} | stamped
    if stamped:  # which shipped weights it was built from (the demo's cache checks it)
        assert m.exporter_versions[DEFAULT_WEIGHTS_KEY] == sha256_file(bw.DEFAULT_WEIGHTS)
    assert "MiniLM" in m.graphs["text_encoder"].weights_source and m.graphs["text_encoder"].trained
    assert all(m.graphs[r].trained for r in ("mtcnn_pnet", "mtcnn_rnet", "mtcnn_onet"))
    if bw.default_weights() is None:
        assert sorted(m.untrained_components) == ["face_encoder", "fusion"]
        assert "UNTRAINED" in m.description
    assert (m.fusion.variant, m.fusion.padding) == ("masked", "dynamic")
    face = m.graphs["face_encoder"]
    assert not face.trained and "BatchNorm running statistics re-estimated on real face crops" in face.notes
    assert m.fusion.agreement_gates and all(g.passed for g in m.fusion.agreement_gates)
    assert (m.text.pad_id, m.text.bos_id, m.text.eos_id, m.text.mask_token) == (0, 101, 102, "[MASK]")
    assert m.text.truncation_side == "left" and m.text.max_tokens == 256 and m.text.hidden_size == 384
    assert m.extra_files == {"tokenizer.json": sha256_file(default_bundle / "tokenizer.json")}
    for role, g in m.graphs.items():
        fp32 = g.files["fp32"]
        assert fp32.gates and all(x.passed for x in fp32.gates), role
        assert fp32.sha256 == sha256_file(default_bundle / fp32.file)
        assert g.int8_status == "kept" or g.int8_status.startswith("rejected: "), (role, g.int8_status)
        if "int8" in g.files:
            assert all(x.passed for x in g.files["int8"].gates), role
    whole = [x for x in m.graphs["fusion"].files["fp32"].gates if x.name.startswith("whole VL2E forward")]
    assert len(whole) == 2 and whole[0].value < 1e-4 and "[0, 1, 7, 100]" in whole[0].inputs
    # No temporary folder left beside the bundle.
    assert not [p for p in default_bundle.parent.iterdir() if ".partial-" in p.name]


@pytest.mark.slow
def test_default_bundle_opens_and_refuses_a_corrupt_copy(default_bundle, tmp_path):
    for precision in ("fp32", "auto"):
        bundle = open_bundle(default_bundle, BundleOptions(precision=precision))
        assert set(bundle.sessions) == set(GRAPH_ROLES)
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(default_bundle, copy)
    with open(copy / "fusion.onnx", "r+b") as fh:
        fh.seek(100)
        fh.write(b"\x00\x01\x02\x03")
    with pytest.raises(ManifestError, match="fusion.onnx"):
        verify_hashes(Manifest.load(copy), copy)


@pytest.mark.slow
def test_default_bundle_large_graphs_keep_their_weights_beside_them(default_bundle, tmp_path):
    import shutil

    import onnx

    m = Manifest.load(default_bundle)
    split = {f.file: f for g in m.graphs.values() for f in g.files.values() if f.data_file}
    assert {"text_encoder.onnx", "fusion.onnx", "face_encoder.onnx"} <= set(split)
    for f in split.values():
        assert f.data_file == f.file + ".data"
        assert f.data_sha256 == sha256_file(default_bundle / f.data_file)
        assert f.data_size_bytes == (default_bundle / f.data_file).stat().st_size > 4 << 20
        assert (default_bundle / f.file).stat().st_size < 4 << 20  # the graph file holds no weights
    for f in (f for g in m.graphs.values() for f in g.files.values() if not f.data_file):
        assert f.size_bytes < 4 << 20, f.file
    # every MatMul of the int8 fusion with a constant weight is quantized, the shared module's too
    if "int8" in m.graphs["fusion"].files:
        graph = onnx.load(str(default_bundle / m.graphs["fusion"].files["int8"].file)).graph
        consts = {i.name for i in graph.initializer} | {n.output[0] for n in graph.node
                                                        if n.op_type in ("Identity", "Constant")}
        float_weights = [n.name for n in graph.node if n.op_type == "MatMul" and n.input[1] in consts]
        assert float_weights == []
    copy = tmp_path / "copy"
    shutil.copytree(default_bundle, copy)
    data = copy / split["text_encoder.onnx"].data_file
    with open(data, "r+b") as fh:
        fh.seek(data.stat().st_size // 2)
        fh.write(b"\x00\x01\x02\x03")
    with pytest.raises(ManifestError, match="text_encoder.onnx.data"):
        open_bundle(copy)
    data.unlink()
    with pytest.raises(ManifestError, match="text_encoder.onnx.data: missing"):
        open_bundle(copy)


def test_existing_output_folder_is_refused(tmp_path, capsys):
    out = tmp_path / "bundle"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(bw.BundleError, match="--overwrite"):
        bw.build_bundle(bw.ExportOptions(out=out, default=True))
    assert ugotme_main(["export", "--default", "--out", str(out)]) == 2
    assert (out / "keep.txt").read_text() == "mine"
    assert list(tmp_path.iterdir()) == [out]  # nothing half-written beside it


def test_missing_and_corrupt_checkpoints_are_errors(tmp_path):
    missing = tmp_path / "nope.pt"
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        bw.build_bundle(bw.ExportOptions(out=tmp_path / "b1", checkpoint=missing))
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"PK\x03\x04 this is not a torch file" * 10)
    assert ugotme_main(["export", "--checkpoint", str(corrupt), "--out", str(tmp_path / "b2")]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["corrupt.pt"]


@pytest.fixture(scope="module")
def reference_ckpt(tmp_path_factory):
    """A reference-format checkpoint (small RoBERTa text encoder) and its text-encoder folder with a
    tokenizer that fits its 1000-entry vocabulary (a MELD BPE of 900 tokens)."""
    from reference_checkpoint import add_fitting_tokenizer, make_reference_checkpoint

    root = tmp_path_factory.mktemp("refckpt")
    text_dir = root / "text"
    ckpt = root / "vl2e_reference.pt"
    make_reference_checkpoint(ckpt, text_dir)
    add_fitting_tokenizer(text_dir, _meld())
    return ckpt, text_dir


def test_text_encoder_folder_that_does_not_match_is_an_error(reference_ckpt, tmp_path):
    ckpt, _ = reference_ckpt
    minilm = bw.minilm_dir()  # hidden 384, the checkpoint's text_linear expects 64
    with pytest.raises(CheckpointError, match="does not match"):
        bw.build_bundle(bw.ExportOptions(out=tmp_path / "b", checkpoint=ckpt, fmt="reference",
                                         text_encoder_dir=minilm))
    assert not (tmp_path / "b").exists() and list(tmp_path.iterdir()) == []


def test_tokenizer_that_does_not_fit_the_encoder_is_an_error():
    from ugotme.export.graphs.tokenizer import TokenizerRecord
    from ugotme.export.models.vl2e import VL2EConfig

    cfg = VL2EConfig(text_hidden=64, pad_id=1, text_encoder_config={"vocab_size": 1000, "hidden_size": 64})
    rec = TokenizerRecord("tokenizer.json", "0" * 64, "x", 30522, 101, 102, 0, 103, "[MASK]")
    with pytest.raises(bw.BundleError, match="does not match"):
        bw._check_tokenizer_matches(rec, cfg)


def test_reference_checkpoint_without_opt_needs_the_neutral_norm_flag(reference_ckpt, tmp_path):
    ckpt, text_dir = reference_ckpt  # {'model': state_dict}: nothing says how its faces were made
    with pytest.raises(bw.BundleError, match="--neutral-norm on"):
        bw.build_bundle(bw.ExportOptions(out=tmp_path / "b", checkpoint=ckpt, fmt="reference",
                                         text_encoder_dir=text_dir))
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(bw.BundleError, match="reference-format checkpoints only"):
        bw.ExportOptions(out=tmp_path / "b", default=True, neutral_norm=True)


# The reference checkpoint's export in exact mode against the torch reference forward, its pad
# states and whole-forward gate: tests/test_reference_forms.py (the README's command on the forms
# people hold the file in; one export serves both).


# --- options, default weights, CLI ---------------------------------------------------------------

def test_default_weights_flags_come_from_checkpoint_metadata(tmp_path):
    from transformers import BertConfig

    from ugotme.export.models.checkpoint import save_checkpoint
    from ugotme.export.models.vl2e import VL2E, VL2EConfig

    hf = BertConfig(vocab_size=50, hidden_size=16, num_hidden_layers=1, num_attention_heads=2,
                    intermediate_size=32)
    model = VL2E(VL2EConfig.for_text_encoder(hf, variant="masked", hidden=16, heads=2, ffn=32),
                 face_encoder=torch.nn.Identity())
    assert bw.default_weights(tmp_path / "none.pt") is None
    path = tmp_path / "vl2e_default.pt"
    save_checkpoint(path, model, extra={"training": {"options": {"train_text_layers": 2,
                                                                 "train_face_encoder": False}}})
    dw = bw.default_weights(path)
    assert dw.trained == {"text_encoder": True, "face_encoder": False, "fusion": True}
    save_checkpoint(path, model, extra={"trained": {"text_encoder": False}, "weights_source": "run 7"})
    dw = bw.default_weights(path)
    assert dw.trained["text_encoder"] is False and dw.weights_source == "run 7"


def test_options_need_exactly_one_source(tmp_path):
    with pytest.raises(bw.BundleError, match="exactly one"):
        bw.ExportOptions(out=tmp_path, default=True, paper_size=True)
    with pytest.raises(bw.BundleError, match="exactly one"):
        bw.ExportOptions(out=tmp_path)
    with pytest.raises(bw.BundleError, match="variant"):
        bw.ExportOptions(out=tmp_path, default=True, variant="fancy")


def test_cli_flags_parse_into_options(tmp_path):
    from ugotme.cli import build_parser
    from ugotme.export.cli.export import options_from_args

    ckpt, text_dir, face_pt, meld = tmp_path / "c.pt", tmp_path / "dir", tmp_path / "f.pt", tmp_path / "m"
    for f in (ckpt, face_pt):
        f.write_bytes(b"")
    for d in (text_dir, meld):
        d.mkdir()
    args = build_parser().parse_args([
        "export", "--checkpoint", str(ckpt), "--format", "reference", "--text-encoder", str(text_dir),
        "--trust-pickle", "--variant", "reference", "--padding", "dynamic", "--int8", "--out", str(tmp_path / "o"),
        "--overwrite", "--name", "n", "--version", "2", "--face-encoder-weights", str(face_pt), "--meld-dir",
        str(meld), "--neutral-norm", "off"])
    o = options_from_args(args)
    assert (o.checkpoint, o.fmt, o.text_encoder_dir, o.trust_pickle, o.variant, o.padding, o.int8,
            o.overwrite, o.name, o.version, o.face_encoder_weights, o.meld_dir, o.neutral_norm) == (
        ckpt, "reference", text_dir, True, "reference", "dynamic", True, True, "n", "2", face_pt, meld, False)
    assert options_from_args(build_parser().parse_args(["export", "--checkpoint", str(ckpt), "--out", "o"])
                             ).neutral_norm is None
    with pytest.raises(SystemExit):  # a checkpoint that is not there: refused before anything loads
        build_parser().parse_args(["export", "--checkpoint", str(tmp_path / "missing.pt"), "--out", "o"])
    with pytest.raises(SystemExit):
        build_parser().parse_args(["export", "--default", "--paper-size", "--out", "x"])


def test_export_cli_module_does_not_import_torch():
    code = "import sys, ugotme.export.cli.export; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
