"""The text input of VL2E: dialogue turns, the dialogue context and the prompt's token layout.

This is the one definition used by training, export, evaluation and the runtime (torch-free: it
needs only ``tokenizers``, 0.15-0.23 or 1.x, and numpy). The layout reproduces the reference's SPCL-style prompt
(lipzh5/HumanoidVLE ``data_buffers.py`` / the VL2E data loader), for dialogue turns
``u_0 .. u_idx`` where ``u_idx`` is the current one::

    enc(s)   = tokenizer(s) with special tokens              -> [bos] tokens [eos]
    turn_i   = enc(template.turn.format(speaker, text))[1:]  -> tokens [eos]   (bos dropped)
    query    = enc(template.query_prefix)[1:-1]              -> tokens         (bos, eos dropped)
    suffix   = enc(template.suffix with {mask}, {speaker})[1:]
    lidx     = first i in 0..idx-1 with sum(len(turn_i..turn_idx)) + 8 + len(turn_idx) <= max_tokens
               (idx - 1 when none fits, 0 when idx == 0), then lidx = max(lidx, idx - context_turns)
    ids      = [bos] + turn_lidx + ... + turn_idx + query + turn_idx + suffix
    ids      = ids[-max_tokens:]                             (left truncation: keeps the last tokens)

Every turn's text first goes through ``normalise_text`` (the manifest's ``text_replacements``, as the
paper's data code normalises each MELD utterance). Note that, as in the reference, the current turn
appears twice: last in the context and again after the query prefix. The caller pads: ``pad_batch``
to ``max_tokens`` with ``pad_id`` (exact mode, as in training) or to the batch's longest row
(dynamic mode).

Huge text: a turn's text longer than ``MAX_CHARS_PER_TOKEN * max_tokens`` characters is cut to its
last characters before tokenising (bounded cost; left truncation keeps only the last tokens anyway),
and the whole input is left-truncated to ``max_tokens``. Empty (or whitespace-only) text is a
``TurnError``.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Optional, Sequence

import numpy as np
import tokenizers

from ugotme.runtime.errors import ManifestError, TurnError
from ugotme.runtime.bundle.manifest import PromptTemplate, TextConfig
from ugotme.runtime.text.tokenizer_file import TokenizerFile, TokenizerFileError

log = logging.getLogger(__name__)

# The reference's context-length allowance: it keeps context turns while their length + 8 + the
# current turn fits in max_tokens (the 8 stands for the query prefix and prompt).
CONTEXT_ALLOWANCE = 8
# A token never covers more characters than this in practice; longer texts are cut (left) before
# tokenising so a huge text costs bounded time. The kept tail is far longer than max_tokens tokens.
MAX_CHARS_PER_TOKEN = 32

__all__ = ["Tokenizer", "Turn", "DialogueContext", "build_input_ids", "normalise_text", "pad_batch", "render",
           "infer_text_config", "CONTEXT_ALLOWANCE", "MAX_CHARS_PER_TOKEN"]


class Tokenizer:
    """A ``tokenizers.Tokenizer`` configured by ``TextConfig`` (no padding, no truncation inside:
    the prompt layout truncates on its own terms). Works with ``tokenizers`` 0.15-0.23 and 1.x
    (``runtime/text/tokenizer_file.py``)."""

    def __init__(self, tk: "tokenizers.Tokenizer | TokenizerFile", cfg: TextConfig) -> None:
        if not isinstance(tk, TokenizerFile):
            tk = TokenizerFile(tk)
        self._tk = tk
        self.cfg = cfg
        mask_id = tk.token_to_id(cfg.mask_token)
        if mask_id != cfg.mask_id:
            raise ManifestError(f"tokenizer: mask token {cfg.mask_token!r} has id {mask_id}, "
                                f"manifest says {cfg.mask_id}")
        probe = tk.encode("a")
        if len(probe) < 2 or probe[0] != cfg.bos_id or probe[-1] != cfg.eos_id:
            raise ManifestError(f"tokenizer: encoding 'a' gives {probe}; the layout needs it to start "
                                f"with bos {cfg.bos_id} and end with eos {cfg.eos_id}")
        if cfg.pad_id in probe[1:-1]:
            raise ManifestError(f"tokenizer: pad id {cfg.pad_id} is produced for real text")

    @classmethod
    def from_file(cls, path: Path, cfg: TextConfig) -> "Tokenizer":
        """Load a ``tokenizer.json`` file."""
        try:
            tk = TokenizerFile.load(Path(path))
        except TokenizerFileError as exc:
            raise ManifestError(str(exc)) from exc
        return cls(tk, cfg)

    @classmethod
    def from_bundle(cls, bundle_dir: Path, cfg: TextConfig) -> "Tokenizer":
        return cls.from_file(Path(bundle_dir) / cfg.tokenizer_file, cfg)

    @property
    def mask_token(self) -> str:
        return self.cfg.mask_token

    def encode(self, text: str) -> list[int]:
        """Token ids of ``text`` with the special tokens (``[bos] ... [eos]``)."""
        return self._tk.encode(text)

    def encode_many(self, texts: Sequence[str]) -> list[list[int]]:
        return self._tk.encode_batch(texts)

    def decode(self, ids: Iterable[int]) -> str:
        return self._tk.decode([int(i) for i in ids], skip_special_tokens=False)


@dataclass(frozen=True)
class Turn:
    """One dialogue turn. ``text`` must contain a non-space character (TurnError otherwise)."""

    text: str
    speaker: Optional[str] = None
    from_robot: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.text, str):
            raise TurnError(f"turn text must be str, got {type(self.text).__name__}")
        if not self.text.strip():
            raise TurnError("turn text is empty")
        if self.speaker is not None and not isinstance(self.speaker, str):
            raise TurnError(f"speaker must be str or None, got {type(self.speaker).__name__}")


class DialogueContext:
    """The last ``max_turns`` turns of the dialogue, robot and human alike (oldest first).

    Not thread-safe on its own; the Engine serialises turns.
    """

    def __init__(self, max_turns: int = 8) -> None:
        if max_turns < 0:
            raise ValueError(f"max_turns must be >= 0, got {max_turns}")
        self.max_turns = max_turns
        self._turns: deque[Turn] = deque(maxlen=max_turns) if max_turns else deque(maxlen=0)

    def add(self, turn: Turn) -> None:
        self._turns.append(turn)

    def reset(self) -> None:
        self._turns.clear()

    @property
    def turns(self) -> list[Turn]:
        return list(self._turns)

    def __len__(self) -> int:
        return len(self._turns)


def _clip_text(text: str, max_chars: int) -> str:
    return text if len(text) <= max_chars else text[-max_chars:]


def normalise_text(text: str, text_cfg: TextConfig) -> str:
    """``text`` with the bundle's ``text_replacements`` applied in order (the one place they apply)."""
    for old, new in text_cfg.text_replacements:
        text = text.replace(old, new)
    return text


def render(template: str, *, text: str = "", speaker: Optional[str] = None, mask: str = "") -> str:
    """Fill ``{text}``, ``{speaker}``, ``{mask}`` in a template (values are not re-parsed)."""
    if "{speaker}" in template and speaker is None:
        raise TurnError(f"prompt template {template!r} needs a speaker name, the turn has none")
    try:
        return template.format_map({"text": text, "speaker": speaker or "", "mask": mask})
    except (KeyError, IndexError, ValueError) as exc:
        raise ManifestError(f"prompt template {template!r} is malformed: {exc}") from exc


def build_input_ids(tokenizer: Tokenizer, context_turns: Sequence[Turn], current: Turn,
                    template: PromptTemplate, text_cfg: TextConfig) -> np.ndarray:
    """Token ids for ``current`` given the previous turns (oldest first), unpadded.

    Returns (T,) int64 with 3 <= T <= ``text_cfg.max_tokens`` (see the module docstring for the
    layout). ``context_turns`` may hold more than ``context_turns`` turns: only the last
    ``text_cfg.context_turns`` can enter, as in the reference.
    """
    max_len = int(text_cfg.max_tokens)
    max_chars = MAX_CHARS_PER_TOKEN * max_len
    k = max(0, int(text_cfg.context_turns))
    # Only the last k previous turns can enter (lidx >= idx - k); slicing first gives the same lidx.
    turns = list(context_turns)[-k:] if k else []
    turns.append(current)
    rendered = [render(template.turn, text=_clip_text(normalise_text(t.text, text_cfg), max_chars),
                       speaker=t.speaker) for t in turns]
    suffix = render(template.suffix, speaker=current.speaker, mask=tokenizer.mask_token)
    encoded = tokenizer.encode_many(rendered + [template.query_prefix, suffix])
    utt_ids = [e[1:] for e in encoded[:len(turns)]]
    query_ids = encoded[len(turns)][1:-1]
    suffix_ids = encoded[len(turns) + 1][1:]

    idx = len(utt_ids) - 1
    lidx = 0
    # Reference trimming: first context start whose total fits; idx - 1 when none does.
    tail = sum(len(u) for u in utt_ids)
    for lidx in range(idx):
        if tail + CONTEXT_ALLOWANCE + len(utt_ids[idx]) <= max_len:
            break
        tail -= len(utt_ids[lidx])
    lidx = max(lidx, idx - k)

    ids: list[int] = [text_cfg.bos_id]
    for u in utt_ids[lidx:]:
        ids.extend(u)
    ids.extend(query_ids)
    ids.extend(utt_ids[idx])
    ids.extend(suffix_ids)
    if len(ids) > max_len:
        log.debug("text input of %d tokens truncated (%s) to %d", len(ids), text_cfg.truncation_side,
                  max_len)
        ids = ids[-max_len:] if text_cfg.truncation_side == "left" else ids[:max_len]
    return np.asarray(ids, dtype=np.int64)


def pad_batch(rows: Sequence[np.ndarray], pad_to: Optional[int], pad_id: int
              ) -> tuple[np.ndarray, np.ndarray]:
    """Right-pad id rows into a batch.

    rows: B arrays (T_i,) of token ids. pad_to: the fixed length (exact mode) or None (the longest
    row, dynamic mode). Returns ids (B, T) int64 and mask (B, T) int64 with mask = ids != pad_id,
    as the reference model computes it. A row longer than ``pad_to`` is a TurnError.
    """
    if not rows:
        raise TurnError("pad_batch needs at least one row")
    longest = max(len(r) for r in rows)
    width = longest if pad_to is None else int(pad_to)
    if longest > width:
        raise TurnError(f"a row of {longest} tokens does not fit pad_to={width}")
    width = max(width, 1)
    ids = np.full((len(rows), width), pad_id, dtype=np.int64)
    for i, r in enumerate(rows):
        ids[i, :len(r)] = r
    mask = (ids != pad_id).astype(np.int64)
    return ids, mask


def infer_text_config(tokenizer_file: Path, *, max_tokens: int, hidden_size: int, source: str,
                      file_name: Optional[str] = None, context_turns: int = 8) -> TextConfig:
    """A ``TextConfig`` for a tokenizer.json whose post-processor wraps text in bos/eos.

    Special ids are read from the tokenizer itself: bos/eos from encoding "a", the mask token
    among ``<mask>``/``[MASK]`` and the pad token among ``<pad>``/``[PAD]``.
    """
    try:
        tk = TokenizerFile.load(Path(tokenizer_file))
    except TokenizerFileError as exc:
        raise ManifestError(str(exc)) from exc
    probe = tk.encode("a")
    mask_token = next((t for t in ("<mask>", "[MASK]") if tk.token_to_id(t) is not None), None)
    pad_token = next((t for t in ("<pad>", "[PAD]") if tk.token_to_id(t) is not None), None)
    if mask_token is None or pad_token is None or len(probe) < 3:
        raise ManifestError(f"{tokenizer_file}: cannot find mask/pad tokens or bos/eos wrapping")
    return TextConfig(tokenizer_file=file_name or Path(tokenizer_file).name, tokenizer_source=source,
                      max_tokens=max_tokens, truncation_side="left",
                      pad_id=tk.token_to_id(pad_token), bos_id=probe[0], eos_id=probe[-1],
                      mask_token=mask_token, mask_id=tk.token_to_id(mask_token),
                      hidden_size=hidden_size, context_turns=context_turns)
