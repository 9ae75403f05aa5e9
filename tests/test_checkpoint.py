"""VL2E checkpoints: our format round trip (weights_only), the reference format loaded strictly,
the pickle opt-in, and every kind of bad input named in the error."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.export

torch = pytest.importorskip("torch")
sys.path.insert(0, str(Path(__file__).parent))  # tests/reference_checkpoint.py
pytest.importorskip("transformers")
pytest.importorskip("ugotme.export.models.inception_resnet_v1")

from reference_checkpoint import (N_WEBFACE_CLASSES, REFERENCE_TSV, OptStandIn,  # noqa: E402
                                  make_reference_checkpoint, read_reference_tsv,
                                  write_small_text_config)
from ugotme.export.models.checkpoint import CheckpointError, load_checkpoint, save_checkpoint  # noqa: E402


def _inputs(seed: int = 0, tokens: int = 256, frames: int = 100):
    """Exact-mode shapes by default (right padding to 256 tokens and 100 frame slots)."""
    gen = torch.Generator().manual_seed(seed)
    ids = torch.randint(3, 1000, (1, tokens), generator=gen)
    ids[0, 0] = 0
    ids[0, 40:] = 1
    faces = torch.rand(1, frames, 3, 160, 160, generator=gen) * 2 - 1
    mask = torch.zeros(1, frames, dtype=torch.long)
    mask[0, :2] = 1  # only real frames are encoded (2 InceptionResnetV1 passes)
    return ids, faces, mask


@pytest.fixture(scope="module")
def ref_files(tmp_path_factory) -> dict:
    """One reference-format file (plain) and its pickled twin, same weights, small text encoder."""
    root = tmp_path_factory.mktemp("ref")
    text_dir = root / "text_encoder"
    state = make_reference_checkpoint(root / "ref.pt", text_dir)
    torch.save({"opt": OptStandIn(), "model": state,
                "optimizer": {"state": {}}}, root / "ref_pickled.pt")
    return {"root": root, "text_dir": text_dir, "state": state, "plain": root / "ref.pt",
            "pickled": root / "ref_pickled.pt"}


@pytest.fixture(scope="module")
def loaded_ref(ref_files):
    return load_checkpoint(ref_files["plain"], fmt="reference", text_encoder_dir=ref_files["text_dir"])


@pytest.mark.skipif(not REFERENCE_TSV.is_file(), reason="shared reference TSV not present")
def test_reference_test_file_has_the_reference_key_set(ref_files):
    tsv = read_reference_tsv()
    state = ref_files["state"]
    non_text = lambda keys: {k for k in keys if not k.startswith("context_encoder.")}  # noqa: E731
    assert non_text(state) == non_text(tsv)
    for key in non_text(state):
        want = (768, 64) if key == "text_linear.weight" else tsv[key]
        assert tuple(state[key].shape) == want, key
    text_tsv = {k for k in tsv if k.startswith("context_encoder.")
                and not any(f".layer.{i}." in k for i in range(2, 24))}
    assert {k for k in state if k.startswith("context_encoder.")} == text_tsv


def test_reference_file_loads_strictly_and_reproduces_its_weights(ref_files, loaded_ref):
    lc = loaded_ref
    assert lc.fmt == "reference" and lc.config.variant == "reference" and not lc.model.training
    assert lc.dropped_keys == ["context_encoder.pooler.dense.bias", "context_encoder.pooler.dense.weight",
                               "vision_encoder.logits.bias", "vision_encoder.logits.weight"]
    c = lc.config
    assert (c.text_hidden, c.hidden, c.heads, c.ffn, c.vision_layers, c.cross_layers, c.max_frames,
            c.num_labels, c.pad_id, c.face_dim) == (64, 768, 12, 3072, 2, 2, 100, 7, 1, 512)
    model_state = lc.model.state_dict()
    for key, value in ref_files["state"].items():
        if key not in lc.dropped_keys:
            assert torch.equal(model_state[key], value), key
    with torch.no_grad():
        logits = lc.model(*_inputs())
    assert logits.shape == (1, 7) and torch.isfinite(logits).all()


def test_our_format_round_trip_with_weights_only(loaded_ref, tmp_path: Path):
    path = tmp_path / "ours.pt"
    save_checkpoint(path, loaded_ref.model, extra={"epoch": 3, "dev_weighted_f1": 0.61})
    raw = torch.load(path, weights_only=True)  # plain data: no pickled objects
    assert raw["format"] == "ugotme-vl2e" and raw["format_version"] == 1
    assert raw["config"]["text_encoder_config"]["hidden_size"] == 64
    back = load_checkpoint(path)  # self-describing: no text encoder folder needed
    assert back.fmt == "ugotme" and back.info["extra"] == {"epoch": 3, "dev_weighted_f1": 0.61}
    assert back.config == loaded_ref.config and back.dropped_keys == []
    with torch.no_grad():
        a, b = loaded_ref.model(*_inputs(1, 48, 4)), back.model(*_inputs(1, 48, 4))
    assert torch.equal(a, b)
    masked = load_checkpoint(path, variant="masked")
    assert masked.config.variant == "masked" and masked.model.config.variant == "masked"


def test_save_refuses_non_plain_extra(loaded_ref, tmp_path: Path):
    with pytest.raises(CheckpointError, match="plain data"):
        save_checkpoint(tmp_path / "x.pt", loaded_ref.model, extra={"opt": object()})
    assert not (tmp_path / "x.pt").exists()


def test_training_file_with_foreign_objects_loads_without_opt_in(ref_files, caplog):
    """Foreign classes under opt/optimizer become inert stand-ins: no --trust-pickle needed."""
    with caplog.at_level(logging.INFO, logger="ugotme.export.models.checkpoint"):
        lc = load_checkpoint(ref_files["pickled"], text_encoder_dir=ref_files["text_dir"])
    assert lc.fmt == "reference" and lc.form == "training file"
    assert lc.info["other_top_level_keys"] == ["opt", "optimizer"]
    assert any("reference_checkpoint.OptStandIn" in r.getMessage() for r in caplog.records)
    assert lc.options == {}  # not an omegaconf config: no plain values to read
    model_state = lc.model.state_dict()
    assert all(torch.equal(model_state[k], v) for k, v in ref_files["state"].items() if k in model_state)


def test_foreign_objects_outside_opt_need_the_opt_in(ref_files, tmp_path: Path, caplog):
    path = tmp_path / "extra_object.pt"
    torch.save({"model": ref_files["state"], "run": OptStandIn()}, path)
    with pytest.raises(CheckpointError, match="--trust-pickle") as err:
        load_checkpoint(path, text_encoder_dir=ref_files["text_dir"])
    assert "reference_checkpoint.OptStandIn (at run)" in str(err.value)
    with caplog.at_level(logging.WARNING, logger="ugotme.export.models.checkpoint"):
        lc = load_checkpoint(path, text_encoder_dir=ref_files["text_dir"], allow_pickle=True)
    assert any("unpickling" in r.message for r in caplog.records)
    assert lc.fmt == "reference" and "run" in lc.info["other_top_level_keys"]


def _edited(ref_files, tmp_path: Path, name: str, edit) -> Path:
    state = dict(ref_files["state"])
    edit(state)
    path = tmp_path / name
    torch.save({"model": state}, path)
    return path


def test_missing_unexpected_and_mismatched_keys_are_named(ref_files, tmp_path: Path):
    text_dir = ref_files["text_dir"]

    def drop(state):
        del state["cm_tv_transformer.layers.1.fc2.bias"]
        del state["cm_tv_transformer.version"]
    with pytest.raises(CheckpointError, match="missing keys 2") as err:
        load_checkpoint(_edited(ref_files, tmp_path, "missing.pt", drop), text_encoder_dir=text_dir)
    assert "cm_tv_transformer.layers.1.fc2.bias" in str(err.value)

    def extra(state):
        for i in range(12):
            state[f"audio_utt_transformer.layers.{i}.weight"] = torch.zeros(2)
    with pytest.raises(CheckpointError, match=r"unexpected keys 12: .*\(\+2 more\)"):
        load_checkpoint(_edited(ref_files, tmp_path, "extra.pt", extra), text_encoder_dir=text_dir)

    def reshape(state):
        state["additive_attn.query_vector"] = torch.zeros(767)
    with pytest.raises(CheckpointError, match=r"shape mismatches 1: additive_attn.query_vector \(767,\)"):
        load_checkpoint(_edited(ref_files, tmp_path, "shape.pt", reshape), text_encoder_dir=text_dir)


def test_text_encoder_folder_must_match(ref_files, tmp_path: Path):
    with pytest.raises(CheckpointError, match="--text-encoder"):
        load_checkpoint(ref_files["plain"], fmt="reference")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(ref_files["plain"], text_encoder_dir=tmp_path / "nowhere")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(CheckpointError, match="config.json"):
        load_checkpoint(ref_files["plain"], text_encoder_dir=empty)
    from transformers import RobertaConfig

    wider = tmp_path / "wider"
    RobertaConfig(hidden_size=96, num_hidden_layers=2, num_attention_heads=2, intermediate_size=128,
                  vocab_size=1000, max_position_embeddings=260, type_vocab_size=1).save_pretrained(wider)
    with pytest.raises(CheckpointError, match="hidden_size is 96"):
        load_checkpoint(ref_files["plain"], text_encoder_dir=wider)
    deeper = tmp_path / "deeper"
    cfg = write_small_text_config(deeper)
    cfg.num_hidden_layers = 3
    cfg.vocab_size = 1200
    cfg.save_pretrained(deeper)
    with pytest.raises(CheckpointError, match=f"text encoder folder {deeper} does not match") as err:
        load_checkpoint(ref_files["plain"], text_encoder_dir=deeper)
    assert "3 layers in the folder, 2 in the checkpoint" in str(err.value)
    assert "a vocabulary of 1200 tokens in the folder, 1000 in the checkpoint" in str(err.value)


def test_missing_and_corrupt_files(ref_files, tmp_path: Path):
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "absent.pt")
    good = ref_files["plain"].read_bytes()
    cases = {"truncated.pt": good[: len(good) // 3], "text.pt": b"not a checkpoint\n",
             "empty.pt": b"", "noise.pt": bytes(range(256)) * 8}
    for name, blob in cases.items():
        (tmp_path / name).write_bytes(blob)
        for allow in (False, True):
            with pytest.raises(CheckpointError, match="corrupt|unpickling failed"):
                load_checkpoint(tmp_path / name, allow_pickle=allow)


def test_format_detection_and_bad_arguments(ref_files, tmp_path: Path):
    with pytest.raises(CheckpointError, match="asked for format 'ugotme'"):
        load_checkpoint(ref_files["plain"], fmt="ugotme")
    torch.save({"weights": {"a": torch.zeros(1)}}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="neither our format"):
        load_checkpoint(tmp_path / "other.pt")
    torch.save({"model": {"a": 1}}, tmp_path / "nontensor.pt")
    with pytest.raises(CheckpointError, match="state dict of named tensors"):
        load_checkpoint(tmp_path / "nontensor.pt", text_encoder_dir=ref_files["text_dir"])
    with pytest.raises(CheckpointError, match="format 'zip'"):
        load_checkpoint(ref_files["plain"], fmt="zip")
    with pytest.raises(CheckpointError, match="variant"):
        load_checkpoint(ref_files["plain"], variant="fast", text_encoder_dir=ref_files["text_dir"])


def test_our_format_version_and_config_are_checked(loaded_ref, tmp_path: Path):
    path = tmp_path / "ours.pt"
    save_checkpoint(path, loaded_ref.model)
    raw = torch.load(path, weights_only=True)
    raw["format_version"] = 2
    torch.save(raw, tmp_path / "v2.pt")
    with pytest.raises(CheckpointError, match="format_version 2"):
        load_checkpoint(tmp_path / "v2.pt")
    raw["format_version"] = 1
    raw["config"] = {**raw["config"], "hidden": 700}
    torch.save(raw, tmp_path / "badcfg.pt")
    with pytest.raises(CheckpointError, match="hidden 700 is not a multiple"):
        load_checkpoint(tmp_path / "badcfg.pt")


@pytest.mark.skipif(not REFERENCE_TSV.is_file(), reason="shared reference TSV not present")
def test_logits_layer_size_constant_matches_tsv():
    assert read_reference_tsv()["vision_encoder.logits.weight"] == (N_WEBFACE_CLASSES, 512)
