"""Training data: MELD utterances as prompt ids, the cached frozen text states, the face sequences
and the batches.

Inputs are built by the one text definition (``ugotme.runtime.text.prompt``) with the training prompt
(speaker names, as in the paper), from the tokenizer file the bundle will ship (written by
``tokenizer_export.export_tokenizer``), so training, export and evaluation tokenise alike.

CPU speed trick: the frozen bottom of the text encoder runs once (in eval mode, so without
dropout) and its hidden states are cached in memory (``TextStateCache``: float16, ragged); each step
runs only the trainable top layers and the fusion head. Face embeddings are cached the same way when
the face encoder is frozen (``FaceStore.cache_embeddings``).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np
import torch
from torch import nn

from ugotme.runtime.bundle.manifest import FacePreprocess, TextConfig
from ugotme.runtime.text.prompt import Tokenizer, Turn, build_input_ids

from ugotme.export.training import meld
from ugotme.export.training.options import TrainError

log = logging.getLogger(__name__)

__all__ = ["Example", "build_examples", "text_config_for", "load_text_encoder", "encoder_layers",
           "TextStateCache", "FaceStore", "pad_ids", "index_batches", "bf16_autocast"]


@dataclass
class Example:
    """One utterance: its prompt ids (T,) int64 (unpadded), its label and where it comes from."""

    ids: np.ndarray
    label: int
    dialogue_id: int
    utterance_id: int
    key: str


def build_examples(dialogues: Sequence[meld.Dialogue], tokenizer: Tokenizer, text_cfg: TextConfig,
                   template: Any = None) -> list[Example]:
    """Every utterance with its previous turns as context, prompt ``template`` (default: training)."""
    template = template if template is not None else text_cfg.training_prompt
    out = []
    for d in dialogues:
        turns = [Turn(u.text, u.speaker) for u in d.utterances]
        for i, u in enumerate(d.utterances):
            ids = build_input_ids(tokenizer, turns[:i], turns[i], template, text_cfg)
            out.append(Example(ids, u.label, u.dialogue_id, u.utterance_id, u.key))
    return out


def text_config_for(text_encoder_dir: Path, work_dir: Path, *, max_tokens: int, hidden_size: int,
                    context_turns: int) -> tuple[TextConfig, Tokenizer]:
    """The TextConfig and Tokenizer the bundle will use, from the text encoder's folder."""
    from ugotme.export.graphs.tokenizer import export_tokenizer

    record = export_tokenizer(Path(text_encoder_dir), Path(work_dir))
    cfg = dataclasses.replace(record.text_config(max_tokens=max_tokens, hidden_size=hidden_size),
                              context_turns=context_turns)
    return cfg, Tokenizer.from_file(Path(work_dir) / record.file, cfg)


def load_text_encoder(text_encoder_dir: Path) -> nn.Module:
    """The pretrained Hugging Face encoder of a local folder (no pooler, eager attention)."""
    from transformers import AutoModel

    try:
        model = AutoModel.from_pretrained(str(text_encoder_dir), local_files_only=True,
                                          attn_implementation="eager")
    except (OSError, ValueError) as exc:
        raise TrainError(f"text encoder folder {text_encoder_dir}: {exc}") from exc
    if getattr(model, "pooler", None) is not None:
        model.pooler = None
    return model


def encoder_layers(text_encoder: nn.Module) -> nn.ModuleList:
    """The transformer layers of a BERT/RoBERTa-style encoder (``encoder.layer``)."""
    layers = getattr(getattr(text_encoder, "encoder", None), "layer", None)
    if not isinstance(layers, nn.ModuleList):
        raise TrainError(f"{type(text_encoder).__name__} has no encoder.layer list; partial freezing "
                         "needs a BERT/RoBERTa-style encoder (use --train-text-layers -1)")
    return layers


def bf16_autocast(enabled: bool) -> torch.autocast:
    """bfloat16 autocast on the CPU when ``enabled`` (a no-op context otherwise)."""
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=enabled)


def pad_ids(rows: Sequence[np.ndarray], pad_id: int, pad_to: Optional[int]) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, T) int64 ids and (B, T) int64 mask of ``rows``, padded to ``pad_to`` or the longest."""
    from ugotme.runtime.text.prompt import pad_batch

    ids, mask = pad_batch(rows, pad_to, pad_id)
    return torch.from_numpy(ids), torch.from_numpy(mask)


class TextStateCache:
    """Hidden states below the trainable top layers, computed once (float16, ragged in one tensor).

    ``split`` = number of frozen layers: 0 caches the embedding output, L caches the final states.
    """

    def __init__(self, text_encoder: nn.Module, examples: Sequence[Example], split: int, pad_id: int,
                 batch_size: int = 32, bf16: bool = False) -> None:
        self.split = split
        lengths = np.array([len(e.ids) for e in examples], dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(lengths)])
        hidden = int(text_encoder.config.hidden_size)
        self.states = torch.empty(int(self.offsets[-1]), hidden, dtype=torch.float16)
        order = np.argsort(lengths, kind="stable")  # similar lengths together: little padding
        was_training = text_encoder.training
        text_encoder.eval()
        t0 = time.monotonic()
        with torch.no_grad(), bf16_autocast(bf16):
            for start in range(0, len(order), batch_size):
                idx = order[start:start + batch_size]
                ids, mask = pad_ids([examples[i].ids for i in idx], pad_id, None)
                out = text_encoder(input_ids=ids, attention_mask=mask, output_hidden_states=True)
                hs = out.hidden_states[split]
                for row, i in enumerate(idx):
                    n = int(lengths[i])
                    self.states[self.offsets[i]:self.offsets[i] + n] = hs[row, :n].to(torch.float16)
                if (start // batch_size) % 50 == 0:
                    log.info("caching text states below layer %d: %d/%d utterances (%.0f s)", split,
                             start + len(idx), len(order), time.monotonic() - t0)
        text_encoder.train(was_training)
        log.info("cached %d utterances (%.1f MB) in %.0f s", len(examples),
                 self.states.numel() * 2 / 1e6, time.monotonic() - t0)

    def batch(self, indices: Sequence[int], pad_to: Optional[int]) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, T, H) float32 states and (B, T) int64 mask for examples ``indices``."""
        lengths = [int(self.offsets[i + 1] - self.offsets[i]) for i in indices]
        width = pad_to or max(lengths)
        out = torch.zeros(len(indices), width, self.states.shape[1])
        mask = torch.zeros(len(indices), width, dtype=torch.int64)
        for row, (i, n) in enumerate(zip(indices, lengths)):
            out[row, :n] = self.states[self.offsets[i]:self.offsets[i] + n].float()
            mask[row, :n] = 1
        return out, mask


class FaceStore:
    """One split's face sequences written by ``extract-faces`` (``<key>.npz``, see faces_extract).

    ``cache_embeddings`` (frozen face encoder) stores embeddings once; otherwise crops are
    preprocessed per batch.
    """

    def __init__(self, faces_dir: Path, face_cfg: FacePreprocess) -> None:
        from ugotme.export.training.faces_extract import load_face_sequence

        self.dir = Path(faces_dir)
        if not self.dir.is_dir():
            raise TrainError(f"faces folder {faces_dir} does not exist")
        self.cfg = face_cfg
        self._load = load_face_sequence
        self._emb: dict[str, torch.Tensor] = {}

    def count(self, keys: Sequence[str]) -> int:
        """How many of ``keys`` have a non-empty stored face sequence."""
        return sum(1 for k in keys if (c := self._load(self.dir, k)) is not None and len(c) > 0)

    def inputs(self, key: str) -> Optional[np.ndarray]:
        """(N, 3, 160, 160) float32 encoder inputs of ``key`` (N <= max_frames), or None."""
        from ugotme.export.training.faces_extract import encoder_inputs

        crops = self._load(self.dir, key)
        if crops is None or len(crops) == 0:
            return None
        return encoder_inputs(crops[: self.cfg.max_frames], self.cfg)

    def cache_embeddings(self, face_encoder: nn.Module, keys: Sequence[str]) -> None:
        """Embed the face sequences of ``keys`` once with the frozen ``face_encoder`` (float16)."""
        face_encoder.eval()
        with torch.no_grad():
            for n, key in enumerate(keys):
                x = self.inputs(key)
                if x is not None:
                    self._emb[key] = face_encoder(torch.from_numpy(x)).to(torch.float16)
                if n % 500 == 0:
                    log.info("face embeddings: %d/%d utterances", n, len(keys))

    def batch(self, keys: Sequence[str], face_encoder: Optional[nn.Module], face_dim: int,
              pad_to: Optional[int]) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, F, face_dim) float32 embeddings and (B, F) int64 mask."""
        seqs: list[Optional[torch.Tensor]] = []
        for key in keys:
            if face_encoder is None:
                emb = self._emb.get(key)
                seqs.append(emb.float() if emb is not None else None)
            else:
                x = self.inputs(key)
                seqs.append(face_encoder(torch.from_numpy(x)) if x is not None else None)
        width = pad_to or max([1] + [len(s) for s in seqs if s is not None])
        out = torch.zeros(len(keys), width, face_dim)
        mask = torch.zeros(len(keys), width, dtype=torch.int64)
        for row, s in enumerate(seqs):
            if s is not None:
                out[row, :len(s)] = s
                mask[row, :len(s)] = 1
        return out, mask


def index_batches(examples: Sequence[Example], batch_size: int, rng: np.random.Generator,
                  shuffle: bool) -> list[list[int]]:
    """Index batches of similar lengths (less padding), in shuffled order when training."""
    n = len(examples)
    if not shuffle:
        order = np.argsort([len(e.ids) for e in examples], kind="stable")
        return [order[i:i + batch_size].tolist() for i in range(0, n, batch_size)]
    perm = rng.permutation(n)
    # Sort within chunks of 50 batches by length, then shuffle the batches.
    chunk = batch_size * 50
    batches = []
    for start in range(0, n, chunk):
        part = perm[start:start + chunk]
        part = part[np.argsort([len(examples[i].ids) for i in part], kind="stable")]
        batches += [part[i:i + batch_size].tolist() for i in range(0, len(part), batch_size)]
    return [batches[i] for i in rng.permutation(len(batches))]
