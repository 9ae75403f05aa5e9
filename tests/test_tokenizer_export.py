"""tokenizer.json export: from a Hugging Face folder (fast or slow files) and the MELD BPE."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from ugotme.runtime.text.prompt import Tokenizer

pytest.importorskip("transformers")
pytest.importorskip("torch")  # ugotme.export.default_weights needs it

from ugotme.export.default_weights import minilm_dir
from ugotme.export.graphs.tokenizer import (ROBERTA_MASK, ROBERTA_SPECIALS, TokenizerExportError, export_tokenizer,
                                            meld_texts, tokens_per_word, train_meld_bpe)

MELD_DIR = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "meld"




def need_meld() -> Path:
    if not (MELD_DIR / "train_sent_emo.csv").is_file():
        pytest.skip(f"MELD transcripts not found in {MELD_DIR}")
    return MELD_DIR


@pytest.fixture(scope="module")
def meld_bpe(tmp_path_factory):
    out = tmp_path_factory.mktemp("bpe")
    return out, train_meld_bpe(need_meld(), out)


def test_minilm_fast_tokenizer_record(tmp_path):
    rec = export_tokenizer(minilm_dir(), tmp_path)
    assert (rec.bos_id, rec.eos_id, rec.pad_id, rec.mask_id, rec.mask_token) == (101, 102, 0, 103, "[MASK]")
    assert rec.vocab_size == 30522
    data = json.loads((tmp_path / "tokenizer.json").read_text())
    # The runtime truncates the assembled prompt itself: the file must not truncate or pad.
    assert data["truncation"] is None and data["padding"] is None
    cfg = rec.text_config(max_tokens=256, hidden_size=384)
    assert cfg.truncation_side == "left" and cfg.pad_id == 0
    tok = Tokenizer.from_file(tmp_path / "tokenizer.json", cfg)  # the runtime's own checks
    assert tok.encode("hello there") == [101, 7592, 2045, 102]


def test_slow_wordpiece_vocab_converted_like_the_fast_file(tmp_path):
    src = minilm_dir()
    slow = tmp_path / "slow"
    slow.mkdir()
    for name in ("vocab.txt", "tokenizer_config.json", "special_tokens_map.json", "config.json"):
        shutil.copy(src / name, slow / name)
    fast_rec = export_tokenizer(src, tmp_path / "fast")
    slow_rec = export_tokenizer(slow, tmp_path / "out")
    assert "converted from vocab.txt" in slow_rec.source
    assert (slow_rec.bos_id, slow_rec.eos_id, slow_rec.pad_id, slow_rec.mask_id) == \
        (fast_rec.bos_id, fast_rec.eos_id, fast_rec.pad_id, fast_rec.mask_id)
    texts = meld_texts(need_meld(), "dev")[:50]
    a = Tokenizer.from_file(tmp_path / "fast" / "tokenizer.json", fast_rec.text_config(max_tokens=256, hidden_size=384))
    b = Tokenizer.from_file(tmp_path / "out" / "tokenizer.json", slow_rec.text_config(max_tokens=256, hidden_size=384))
    assert a.encode_many(texts) == b.encode_many(texts)


def test_meld_bpe_has_roberta_specials_and_realistic_ratio(meld_bpe):
    out, rec = meld_bpe
    from tokenizers import Tokenizer as RawTokenizer

    raw = RawTokenizer.from_file(str(out / "tokenizer.json"))
    assert [raw.token_to_id(t) for t in ROBERTA_SPECIALS] == [0, 1, 2, 3]
    assert rec.mask_id == rec.vocab_size - 1 and raw.token_to_id(ROBERTA_MASK) == rec.mask_id
    assert (rec.bos_id, rec.eos_id, rec.pad_id) == (0, 2, 1)
    assert 8000 <= rec.vocab_size <= 50265
    assert "MELD" in rec.source and "NOT RoBERTa" in rec.source
    # "feels <mask>": the mask stays one token (lstrip as in RoBERTa)
    ids = raw.encode("speaker feels <mask>").ids
    assert ids[0] == 0 and ids[-1] == 2 and ids[-2] == rec.mask_id
    ratio = tokens_per_word(out / "tokenizer.json", meld_texts(need_meld(), "dev"))
    assert 1.1 < ratio < 2.0  # measured 1.50 (MiniLM WordPiece: 1.49)


def test_slow_byte_level_bpe_files_convert(tmp_path, meld_bpe):
    """A RoBERTa-style folder with only vocab.json + merges.txt (written from the MELD BPE)."""
    out, rec = meld_bpe
    from tokenizers import Tokenizer as RawTokenizer
    from transformers import RobertaConfig

    folder = tmp_path / "roberta"
    folder.mkdir()
    RawTokenizer.from_file(str(out / "tokenizer.json")).model.save(str(folder))
    (folder / "tokenizer_config.json").write_text(json.dumps({"tokenizer_class": "RobertaTokenizer"}))
    RobertaConfig(vocab_size=rec.vocab_size).save_pretrained(str(folder))
    assert sorted(p.name for p in folder.iterdir()) == ["config.json", "merges.txt", "tokenizer_config.json",
                                                       "vocab.json"]
    conv = export_tokenizer(folder, tmp_path / "bundle")
    assert "converted from vocab.json+merges.txt" in conv.source
    assert (conv.bos_id, conv.eos_id, conv.pad_id, conv.mask_token) == (0, 2, 1, "<mask>")
    a = RawTokenizer.from_file(str(out / "tokenizer.json"))
    b = RawTokenizer.from_file(str(tmp_path / "bundle" / "tokenizer.json"))
    for text in meld_texts(need_meld(), "dev")[:50]:
        assert a.encode(text).ids == b.encode(text).ids


def test_folder_without_tokenizer_files_is_an_error(tmp_path):
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(TokenizerExportError, match="no tokenizer files"):
        export_tokenizer(tmp_path, tmp_path / "out")
    with pytest.raises(TokenizerExportError, match="not a folder"):
        export_tokenizer(tmp_path / "missing", tmp_path / "out")
