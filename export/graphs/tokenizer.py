"""The bundle's tokenizer: one ``tokenizer.json`` (Hugging Face ``tokenizers`` format) that the
torch-free runtime reads, plus a record of its special tokens for the manifest's TextConfig.

Two sources:
  * a user's local Hugging Face folder (``tokenizer.json`` directly, or slow-tokenizer files such
    as ``vocab.json`` + ``merges.txt`` (byte-level BPE, RoBERTa/GPT-2) or ``vocab.txt`` (WordPiece)
    converted by transformers' fast conversion, never touching the network);
  * for the paper-size bundle, where no RoBERTa vocabulary exists offline: a byte-level BPE trained
    here on the MELD train transcripts with RoBERTa's special tokens and ids.

The written file has truncation and padding switched off: the runtime assembles the prompt from
several turns and truncates on the left itself (the reference keeps the last 256 tokens).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from tokenizers import AddedToken, Tokenizer, decoders, models, pre_tokenizers, processors, trainers

from ugotme.runtime.errors import UGotMeError
from ugotme.runtime.bundle.manifest import TextConfig, sha256_file

log = logging.getLogger(__name__)

TOKENIZER_FILE = "tokenizer.json"
TRUNCATION_SIDE = "left"  # the reference keeps the last max_tokens tokens
# RoBERTa's special tokens in id order; <mask> is added last, after the learned vocabulary.
ROBERTA_SPECIALS = ("<s>", "<pad>", "</s>", "<unk>")
ROBERTA_MASK = "<mask>"
DEFAULT_BPE_VOCAB = 16000
_SLOW_FILES = ("vocab.json", "merges.txt", "vocab.txt", "sentencepiece.bpe.model", "spiece.model")


class TokenizerExportError(UGotMeError, ValueError):
    """The folder holds no usable tokenizer, or the tokenizer lacks a token the prompt needs."""


@dataclass(frozen=True)
class TokenizerRecord:
    """The special tokens of an exported tokenizer, ready for the manifest's TextConfig.

    ``bos_id``/``eos_id`` are what the tokenizer's post-processor puts around one turn
    (``<s> ... </s>`` for RoBERTa, ``[CLS] ... [SEP]`` for BERT).
    """

    file: str
    sha256: str
    source: str  # what the tokenizer is, in words
    vocab_size: int
    bos_id: int
    eos_id: int
    pad_id: int
    mask_id: int
    mask_token: str

    def text_config(self, *, max_tokens: int, hidden_size: int) -> TextConfig:
        return TextConfig(tokenizer_file=self.file, tokenizer_source=self.source, max_tokens=max_tokens,
                          truncation_side=TRUNCATION_SIDE, pad_id=self.pad_id, bos_id=self.bos_id,
                          eos_id=self.eos_id, mask_token=self.mask_token, mask_id=self.mask_id,
                          hidden_size=hidden_size)


def export_tokenizer(model_dir: Path, bundle_dir: Path) -> TokenizerRecord:
    """Write ``bundle_dir/tokenizer.json`` from a local Hugging Face model folder.

    Takes the folder's ``tokenizer.json`` when present, else converts its slow-tokenizer files with
    transformers (local files only). Pad and mask tokens come from the folder's tokenizer config.
    """
    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise TokenizerExportError(f"{model_dir}: not a folder")
    fast = model_dir / TOKENIZER_FILE
    slow = [f for f in _SLOW_FILES if (model_dir / f).is_file()]
    if not fast.is_file() and not slow:
        raise TokenizerExportError(
            f"{model_dir}: no tokenizer files (looked for {TOKENIZER_FILE} or one of {list(_SLOW_FILES)})")
    hf = _load_transformers_tokenizer(model_dir)
    if fast.is_file():
        tok = Tokenizer.from_file(str(fast))
        how = f"{TOKENIZER_FILE} from {model_dir.name}"
    else:
        backend = getattr(hf, "backend_tokenizer", None)
        if backend is None:
            raise TokenizerExportError(f"{model_dir}: transformers could not convert {slow} to a fast tokenizer")
        tok = Tokenizer.from_str(backend.to_str())
        how = f"converted from {'+'.join(slow)} of {model_dir.name} by transformers"
    kind = type(tok.model).__name__
    source = f"{kind} tokenizer ({type(hf).__name__}), {how}"
    return _write(tok, bundle_dir, source, pad_token=hf.pad_token, mask_token=hf.mask_token)


def _load_transformers_tokenizer(model_dir: Path):
    """The folder's transformers tokenizer (fast where convertible), from local files only."""
    from transformers import AutoTokenizer  # export side only

    try:
        return AutoTokenizer.from_pretrained(str(model_dir), local_files_only=True)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise TokenizerExportError(f"{model_dir}: transformers could not load its tokenizer: {exc}") from exc


def train_meld_bpe(meld_dir: Path, bundle_dir: Path, *, vocab_size: int = DEFAULT_BPE_VOCAB) -> TokenizerRecord:
    """Train a RoBERTa-style byte-level BPE on MELD utterances and write ``bundle_dir/tokenizer.json``.

    Special tokens and ids as RoBERTa: <s> 0, <pad> 1, </s> 2, <unk> 3, learned merges, <mask> last;
    a turn encodes as ``<s> ... </s>``. ``vocab_size`` counts everything but <mask>; a corpus as small
    as MELD stops short of it (10,865 with every merge learned) (the record's vocab_size is the real size).
    """
    texts = meld_texts(meld_dir, "train")
    tok = Tokenizer(models.BPE(unk_token=None))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, min_frequency=1, show_progress=False,
                                  special_tokens=list(ROBERTA_SPECIALS),
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator(texts, trainer=trainer, length=len(texts))
    # lstrip as RoBERTa: "feels <mask>" puts the space into the mask token, not a separate token
    tok.add_special_tokens([AddedToken(ROBERTA_MASK, lstrip=True, special=True, normalized=False)])
    bos, eos = ROBERTA_SPECIALS[0], ROBERTA_SPECIALS[2]
    tok.post_processor = processors.RobertaProcessing((eos, tok.token_to_id(eos)), (bos, tok.token_to_id(bos)),
                                                      add_prefix_space=False, trim_offsets=True)
    for i, name in enumerate(ROBERTA_SPECIALS):
        if tok.token_to_id(name) != i:
            raise TokenizerExportError(f"BPE training put {name} at id {tok.token_to_id(name)}, not {i}")
    source = (f"byte-level BPE ({tok.get_vocab_size()} tokens incl. specials) trained by ugotme on the "
              f"{len(texts)} MELD train utterances (train_sent_emo.csv) with RoBERTa's special tokens "
              f"(<s>=0 <pad>=1 </s>=2 <unk>=3, <mask> last); NOT RoBERTa's vocabulary: a stand-in with a "
              f"realistic tokens-per-word ratio for latency work")
    return _write(tok, bundle_dir, source, pad_token=ROBERTA_SPECIALS[1], mask_token=ROBERTA_MASK)


def _write(tok: Tokenizer, bundle_dir: Path, source: str, *, pad_token: str | None,
           mask_token: str | None) -> TokenizerRecord:
    if not mask_token or tok.token_to_id(mask_token) is None:
        raise TokenizerExportError(f"tokenizer has no mask token ({mask_token!r}); the VL2E prompt needs one")
    if not pad_token or tok.token_to_id(pad_token) is None:
        raise TokenizerExportError(f"tokenizer has no pad token ({pad_token!r})")
    tok.no_truncation()  # the runtime truncates the assembled prompt on the left
    tok.no_padding()
    specials = _turn_specials(tok)
    path = Path(bundle_dir) / TOKENIZER_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    tok.save(str(path))
    record = TokenizerRecord(file=TOKENIZER_FILE, sha256=sha256_file(path), source=source,
                             vocab_size=tok.get_vocab_size(), bos_id=specials[0], eos_id=specials[1],
                             pad_id=tok.token_to_id(pad_token), mask_id=tok.token_to_id(mask_token),
                             mask_token=mask_token)
    log.info("tokenizer: %s; bos %d eos %d pad %d mask %s=%d, vocab %d", source, record.bos_id,
             record.eos_id, record.pad_id, mask_token, record.mask_id, record.vocab_size)
    return record


def _turn_specials(tok: Tokenizer) -> tuple[int, int]:
    """(bos, eos) as the post-processor puts them around one turn; error if it adds none."""
    enc = tok.encode("hello", add_special_tokens=True)
    special = [i for i, m in zip(enc.ids, enc.special_tokens_mask) if m]
    if len(special) < 2 or enc.special_tokens_mask[0] != 1 or enc.special_tokens_mask[-1] != 1:
        raise TokenizerExportError(
            f"tokenizer does not wrap a turn in begin/end tokens (got {enc.tokens}); the prompt layout needs both")
    return enc.ids[0], enc.ids[-1]


def meld_texts(meld_dir: Path, split: str) -> list[str]:
    """Every utterance text of one MELD split, in dialogue order (read by ``ugotme.export.training.meld``)."""
    from ugotme.export.training.meld import MeldError, read_split

    try:
        return [u.text for d in read_split(Path(meld_dir), split) for u in d.utterances]
    except MeldError as exc:
        raise TokenizerExportError(str(exc)) from exc


def tokens_per_word(tokenizer_json: Path, texts: Iterable[str]) -> float:
    """Tokens (without specials) per whitespace-separated word over ``texts``."""
    tok = Tokenizer.from_file(str(tokenizer_json))
    texts = list(texts)
    words = sum(len(t.split()) for t in texts)
    if words == 0:
        raise TokenizerExportError("no words to count")
    tokens = sum(len(e.ids) for e in tok.encode_batch(texts, add_special_tokens=False))
    return tokens / words
