"""Pad states: a RoBERTa encoder gives every pad of a row one state, so a padded row runs as its real
tokens plus one pad with the padded run's numbers; BERT's absolute positions do not, and run in full."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from ugotme.runtime.errors import ManifestError
from ugotme.runtime.bundle.manifest import PAD_STATES_POSITIONAL, PAD_STATES_SHARED, ROLE_TEXT, Manifest
from ugotme.runtime.bundle.sessions import make_session
from ugotme.runtime.text.prompt import Tokenizer, Turn, build_input_ids, pad_batch
from ugotme.runtime.text.encoder import TextEncoder

MELD_DIR = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "meld"


class RecordingSession:
    """Passes runs to a real session and keeps the (B, T) shape of each run's ids."""

    def __init__(self, session) -> None:
        self.session = session
        self.shapes: list[tuple[int, ...]] = []

    def run(self, names, feeds, run_options=None):
        self.shapes.append(tuple(feeds["input_ids"].shape))
        return self.session.run(names, feeds, run_options)


def _meld_dialogues(n: int = 4) -> list[list[str]]:
    if not (MELD_DIR / "dev_sent_emo.csv").is_file():
        pytest.skip(f"MELD transcripts not found in {MELD_DIR}")
    from ugotme.export.training.meld import read_split

    return [[u.text for u in d.utterances] for d in read_split(MELD_DIR.resolve(), "dev")[:n]]


def _prompts(tokenizer: Tokenizer, cfg, dialogues: list[list[str]]) -> list[np.ndarray]:
    """Real prompts as the runtime builds them: each turn with up to the context limit before it."""
    rows = []
    for turns in dialogues:
        for i in range(1, len(turns), 3):
            ctx = [Turn(t) for t in turns[max(0, i - cfg.context_turns):i]]
            rows.append(np.asarray(build_input_ids(tokenizer, ctx, Turn(turns[i]), cfg.deployment_prompt, cfg)))
    return rows


@pytest.fixture(scope="module")
def roberta_text(tmp_path_factory):
    """A small random RoBERTa exported as the bundle's text encoder (fp32 and int8 where kept), with
    a MELD BPE tokenizer and real MELD prompts."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("transformers")
    from transformers import AutoModel, RobertaConfig

    from reference_checkpoint import SMALL_ROBERTA
    from ugotme.export.graphs import text as tx
    from ugotme.export.graphs.tokenizer import train_meld_bpe

    dialogues = _meld_dialogues()
    out = tmp_path_factory.mktemp("roberta-text")
    rec = train_meld_bpe(MELD_DIR.resolve(), out, vocab_size=900)
    torch.manual_seed(0)
    model = AutoModel.from_config(RobertaConfig(**SMALL_ROBERTA), add_pooling_layer=False).eval()
    cfg = rec.text_config(max_tokens=256, hidden_size=SMALL_ROBERTA["hidden_size"])
    spec = tx.export_text_encoder(model, out / rec.file, out, int8=True, real_texts=dialogues[0], trained=False,
                                  weights_source="random", pad_id=rec.pad_id)
    rows = _prompts(Tokenizer.from_file(out / rec.file, cfg), cfg, dialogues)
    return out, spec, cfg, rows, model


def test_roberta_pads_are_shared_and_the_short_run_gives_the_padded_numbers(roberta_text):
    from ugotme.export.graphs.pad_states import PAD_STATES_TOLERANCE, measure_pad_states
    from ugotme.export.graphs import text as tx

    out, spec, cfg, rows, model = roberta_text
    outcome = measure_pad_states(spec, out, cfg, rows, pad_to=256)
    assert outcome.mode == PAD_STATES_SHARED
    assert set(outcome.gates) == set(spec.files) and all(g.passed for g in outcome.gates.values())
    assert max(g.value for g in outcome.gates.values()) <= PAD_STATES_TOLERANCE

    shared = dataclasses.replace(cfg, pad_states=PAD_STATES_SHARED)
    picked = [rows[0][-30:], rows[1][-90:], rows[2][-7:]]
    longest = max(len(p) for p in picked)
    assert 30 < longest < 128
    ids, mask = pad_batch(picked, 256, cfg.pad_id)  # right-padded, as the runtime pads
    for precision, record in spec.files.items():
        session = make_session(out / record.file)
        padded = session.run(None, {"input_ids": ids, "attention_mask": mask})[0]
        rec = RecordingSession(session)
        got = TextEncoder(rec, spec, shared).encode(ids, mask)
        assert rec.shapes == [(3, longest + 1)]  # the longest row's real tokens and one pad
        assert got.shape == padded.shape
        assert np.abs(got - padded).max() <= 1e-6 * np.abs(padded).max(), precision
    ref = tx.torch_states(tx.TextEncoderWrapper(model), ids, mask)
    fp32 = TextEncoder(make_session(out / spec.files["fp32"].file), spec, shared).encode(ids, mask)
    assert np.abs(fp32 - ref).max() < 1e-4  # every position, pads included, against torch


def test_rows_without_two_pads_and_positional_bundles_run_in_full(roberta_text):
    out, spec, cfg, rows, _ = roberta_text
    session = make_session(out / spec.files["fp32"].file)
    ids, mask = pad_batch([rows[0][-20:]], 21, cfg.pad_id)  # one pad: nothing to save
    rec = RecordingSession(session)
    TextEncoder(rec, spec, dataclasses.replace(cfg, pad_states=PAD_STATES_SHARED)).encode(ids, mask)
    ids, mask = pad_batch([rows[0][-20:]], 256, cfg.pad_id)
    TextEncoder(rec, spec, dataclasses.replace(cfg, pad_states=PAD_STATES_POSITIONAL)).encode(ids, mask)
    assert rec.shapes == [(1, 21), (1, 256)]


def test_a_mask_that_is_not_ids_not_pad_or_not_right_padded_is_refused(roberta_text):
    out, spec, cfg, rows, _ = roberta_text
    enc = TextEncoder(make_session(out / spec.files["fp32"].file), spec,
                      dataclasses.replace(cfg, pad_states=PAD_STATES_SHARED))
    ids, mask = pad_batch([rows[0][-20:]], 40, cfg.pad_id)
    bad = mask.copy()
    bad[0, 5] = 0  # a real token masked out
    with pytest.raises(ValueError):
        enc.encode(ids, bad)
    with pytest.raises(ValueError):
        enc.encode(ids, np.ones_like(mask))  # pads left unmasked
    # Left padding: the fused int8 graph counts a row's real keys from the left (it would be wrong).
    with pytest.raises(ValueError):
        enc.encode(np.roll(ids, 10, axis=1), np.roll(mask, 10, axis=1))


def test_the_default_minilm_bundle_is_positional(default_bundle):
    from ugotme.export.graphs.pad_states import measure_pad_states

    m = Manifest.load(default_bundle)
    assert m.text.pad_states == PAD_STATES_POSITIONAL
    spec = m.graphs[ROLE_TEXT]
    rows = _prompts(Tokenizer.from_bundle(default_bundle, m.text), m.text, _meld_dialogues(2))
    outcome = measure_pad_states(spec, default_bundle, m.text, rows, pad_to=m.text.max_tokens)
    assert outcome.mode == PAD_STATES_POSITIONAL and outcome.gates == {}


def test_manifest_pad_states_is_checked_and_defaults_to_positional(default_bundle):
    data = json.loads((default_bundle / "manifest.json").read_text())
    data["text"].pop("pad_states", None)
    assert Manifest.from_dict(data).text.pad_states == PAD_STATES_POSITIONAL  # bundles from before
    data["text"]["pad_states"] = "sometimes"
    with pytest.raises(ManifestError):
        Manifest.from_dict(data)
