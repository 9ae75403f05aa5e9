"""Training VL2E on MELD: the paper's recipe as a preset, and CPU-sized runs.

Inputs are built by the one text definition (``ugotme.runtime.text``) with the training prompt
(speaker names, as in the paper), from the tokenizer file the bundle will ship (written by
``tokenizer_export.export_tokenizer``), so training, export and evaluation tokenise alike.

Recipe (``PRESETS``):
  paper: AdamW lr 4e-7 for all parameters, weight decay 0.05, batch 16 x accumulation 2, 20 epochs,
         cosine schedule with 2 % warm-up, gradient clipping 10, best dev weighted-F1 kept; the
         reference variant padded exactly (256 tokens, 100 frame slots); face encoder fine-tuned.
  cpu:   the text encoder frozen except its top ``train_text_layers`` layers, a narrow fusion head,
         the masked variant with dynamic padding (exact for it), a few epochs, a higher learning
         rate for the new layers than for the pretrained ones.

CPU speed trick: the frozen bottom of the text encoder runs once (in eval mode, so without
dropout) and its hidden states are cached in memory (float16, ragged); each step runs only the
trainable top layers and the fusion head. Face embeddings are cached the same way when the face
encoder is frozen.

Resumable: after every epoch a training-state file ``<out>.state.pt`` holds the model, optimizer,
scheduler, epoch, history and RNG state as tensors and plain data (``torch.load(weights_only=True)``
reads it); ``resume=True`` continues from it. The best model (by dev weighted-F1) is written in our
checkpoint format (``export/checkpoint.py``) to ``out`` whenever it improves.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np
import torch
from torch import nn

from ugotme.runtime.errors import UGotMeError
from ugotme.runtime.manifest import LABELS, FacePreprocess, TextConfig
from ugotme.runtime.text import Tokenizer, Turn, build_input_ids

from . import meld
from .checkpoint import save_checkpoint
from .metrics import F1Report, f1_report, format_table
from .vl2e import VL2E, VL2EConfig

log = logging.getLogger(__name__)

STATE_SUFFIX = ".state.pt"
STATE_FORMAT = "ugotme-train-state"

__all__ = ["TrainError", "TrainOptions", "TrainResult", "PRESETS", "options_for_preset", "train",
           "Example", "build_examples", "load_text_encoder", "text_config_for", "state_path"]


class TrainError(UGotMeError, ValueError):
    """Training cannot start or continue (bad options, missing data, a state file that does not fit)."""


# --- options -------------------------------------------------------------------------------------

@dataclass
class TrainOptions:
    """Everything a run depends on (recorded in the checkpoint and the state file)."""

    meld_dir: str
    text_encoder_dir: str
    out: str
    faces_dir: str = ""  # "" -> text only (face mask all zero); else <dir>/{train,dev}/<clip>.npz
    preset: str = "cpu"
    epochs: int = 6
    batch_size: int = 32
    accumulation: int = 1
    lr: float = 3e-5  # pretrained parameters (text encoder, face encoder)
    lr_new: float = 3e-4  # new layers (fusion head)
    weight_decay: float = 0.05
    warmup: float = 0.02  # fraction of the optimizer steps
    grad_clip: float = 10.0
    seed: int = 42
    train_text_layers: int = 2  # top N text-encoder layers trained; -1 = all (no cache)
    train_face_encoder: bool = False
    variant: str = "masked"
    padding: str = "dynamic"  # "dynamic" (batch longest) | "exact" (max_tokens, max_frames)
    hidden: int = 256
    heads: int = 8
    ffn: int = 1024
    vision_layers: int = 2
    cross_layers: int = 2
    dropout: float = 0.1
    max_tokens: int = 256
    max_frames: int = 100
    context_turns: int = 8
    limit_dialogues: int = 0  # >0: first N dialogues of each split (tests, smoke runs)
    threads: int = 2  # torch intra-op threads; 1 is faster than 2 on a loaded 2-core machine
    bf16: bool = False  # bfloat16 autocast for matmuls (fp32 master weights); fast with AMX/AVX512-BF16
    log_every: int = 50  # optimizer steps between progress lines
    resume: bool = False
    stop_after_epochs: int = 0  # >0: stop after this many epochs (an interruption; --resume goes on)
    # >=2: after the last epoch, also try the mean of the trained weights at the ends of the last N
    # epochs (all of them when fewer; checkpoint averaging); kept when its dev weighted-F1 beats the
    # best single epoch.
    average_last: int = 0
    command: str = ""  # the command line that started the run, recorded for the model card

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or self.accumulation < 1:
            raise TrainError("epochs, batch_size and accumulation must be >= 1")
        if not 0.0 <= self.warmup < 1.0:
            raise TrainError(f"warmup {self.warmup} must be a fraction in [0, 1)")
        if self.padding not in ("dynamic", "exact"):
            raise TrainError(f"padding {self.padding!r} not in ('dynamic', 'exact')")
        if self.variant == "reference" and self.padding != "exact":
            raise TrainError("the reference variant depends on padding: train it with padding='exact'")
        if self.average_last < 0 or self.average_last == 1:
            raise TrainError(f"average_last {self.average_last} must be 0 (off) or >= 2")

    @property
    def averaged_epochs(self) -> int:
        """How many final epochs checkpoint averaging uses (0: off; a 1-epoch run has none)."""
        n = min(self.average_last, self.epochs)
        return n if n >= 2 else 0


PRESETS: dict[str, dict[str, Any]] = {
    # DESIGN.md section 2, the reference training recipe.
    "paper": dict(epochs=20, batch_size=16, accumulation=2, lr=4e-7, lr_new=4e-7, weight_decay=0.05,
                  warmup=0.02, grad_clip=10.0, train_text_layers=-1, train_face_encoder=True,
                  variant="reference", padding="exact", hidden=768, heads=12, ffn=3072,
                  vision_layers=2, cross_layers=2, dropout=0.1, max_tokens=256, max_frames=100),
    # Two CPU cores: frozen encoder bottom (cached), narrow head, few epochs.
    "cpu": dict(epochs=3, batch_size=32, accumulation=1, lr=5e-5, lr_new=5e-4, weight_decay=0.05,
                warmup=0.05, grad_clip=10.0, train_text_layers=1, train_face_encoder=False,
                variant="masked", padding="dynamic", hidden=256, heads=8, ffn=512,
                vision_layers=2, cross_layers=2, dropout=0.1, max_tokens=256, max_frames=100,
                bf16=True, average_last=2),
}


def options_for_preset(preset: str, **overrides: Any) -> TrainOptions:
    """TrainOptions from a preset; ``overrides`` (not None) win over the preset's values."""
    if preset not in PRESETS:
        raise TrainError(f"preset {preset!r} not in {sorted(PRESETS)}")
    values = dict(PRESETS[preset])
    values.update({k: v for k, v in overrides.items() if v is not None})
    return TrainOptions(preset=preset, **values)


@dataclass
class EpochRecord:
    epoch: int
    train_loss: float
    dev_weighted_f1: float
    dev_accuracy: float
    dev_per_class: dict[str, float]
    lr: float
    seconds: float


@dataclass
class AverageRecord:
    """The mean of the trained weights at the ends of ``epochs``, evaluated on dev."""

    epochs: list[int]
    dev_weighted_f1: float
    dev_accuracy: float
    dev_per_class: dict[str, float]
    kept: bool  # True: it beat the best single epoch and is the checkpoint


@dataclass
class TrainResult:
    checkpoint: str
    best_epoch: int  # the best single epoch, or the last averaged one when the average was kept
    best_dev_weighted_f1: float
    history: list[EpochRecord] = field(default_factory=list)
    seconds: float = 0.0
    utterances_with_faces: int = 0  # train + dev utterances that had a stored face sequence
    average: Optional[AverageRecord] = None

    @property
    def best_model(self) -> str:
        return describe_best(self.best_epoch, self.average if self.average and self.average.kept else None)


def describe_best(best_epoch: int, kept_average: Optional[AverageRecord]) -> str:
    """'epoch 4' or 'mean of epochs 4, 5': what the checkpoint holds."""
    if kept_average is not None:
        return "mean of epochs " + ", ".join(str(e) for e in kept_average.epochs)
    return f"epoch {best_epoch}"


def state_path(out: Path) -> Path:
    out = Path(out)
    return out.with_name(out.name + STATE_SUFFIX)


# --- data --------------------------------------------------------------------------------------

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
    from .tokenizer_export import export_tokenizer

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


def _autocast(enabled: bool):
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=enabled)


def _additive_mask(mask: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """(B, T) 0/1 -> (B, 1, 1, T) additive mask as HF eager attention expects."""
    return (1.0 - mask[:, None, None, :].to(dtype)) * torch.finfo(dtype).min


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
        with torch.no_grad(), _autocast(bf16):
            for start in range(0, len(order), batch_size):
                idx = order[start:start + batch_size]
                ids, mask = _pad_ids([examples[i].ids for i in idx], pad_id, None)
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


def _pad_ids(rows: Sequence[np.ndarray], pad_id: int, pad_to: Optional[int]) -> tuple[torch.Tensor, torch.Tensor]:
    from ugotme.runtime.text import pad_batch

    ids, mask = pad_batch(rows, pad_to, pad_id)
    return torch.from_numpy(ids), torch.from_numpy(mask)


# --- faces -------------------------------------------------------------------------------------

class FaceStore:
    """One split's face sequences written by ``extract-faces`` (``<key>.npz``, see faces_extract).

    ``embed`` (frozen face encoder) caches embeddings; otherwise crops are preprocessed per batch.
    """

    def __init__(self, faces_dir: Path, face_cfg: FacePreprocess) -> None:
        from .faces_extract import load_face_sequence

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
        from .faces_extract import encoder_inputs

        crops = self._load(self.dir, key)
        if crops is None or len(crops) == 0:
            return None
        return encoder_inputs(crops[: self.cfg.max_frames], self.cfg)

    def cache_embeddings(self, face_encoder: nn.Module, keys: Sequence[str]) -> None:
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


# --- the model pieces a step runs --------------------------------------------------------------

class _Runner:
    """Forward of the trainable part: cached states -> top text layers -> fusion -> logits."""

    def __init__(self, model: VL2E, opts: TrainOptions, cache: Optional[TextStateCache],
                 examples: Sequence[Example], faces: Optional[FaceStore]) -> None:
        self.model = model
        self.fusion = model.fusion()
        self.opts = opts
        self.cache = cache
        self.examples = examples
        self.faces = faces
        self.exact = opts.padding == "exact"
        if cache is not None:
            self.top = list(encoder_layers(model.context_encoder))[cache.split:]

    def logits(self, indices: Sequence[int]) -> torch.Tensor:
        """(B, num_labels) float32 logits for examples ``indices``.

        bf16 autocast covers the text layers only: the fusion head is narrow (cheap) and fills
        masked scores with float32's minimum, which bfloat16 cannot hold.
        """
        cfg = self.model.config
        pad_to = self.opts.max_tokens if self.exact else None
        with _autocast(self.opts.bf16):
            if self.cache is None:
                ids, mask = _pad_ids([self.examples[i].ids for i in indices], cfg.pad_id, pad_to)
                states = self.model.text_states(ids, mask)
            else:
                states, mask = self.cache.batch(indices, pad_to)
                if self.top:
                    add = _additive_mask(mask, states.dtype)
                    for layer in self.top:
                        states = layer(states, add)
        states = states.float()
        frames = self.opts.max_frames if self.exact else None
        if self.faces is None:
            f = frames or 1
            emb = torch.zeros(len(indices), f, cfg.face_dim)
            fmask = torch.zeros(len(indices), f, dtype=torch.int64)
        else:
            encoder = self.model.vision_encoder if self.opts.train_face_encoder else None
            with _autocast(self.opts.bf16):
                emb, fmask = self.faces.batch([self.examples[i].key for i in indices], encoder,
                                              cfg.face_dim, frames)
            emb = emb.float()
        return self.fusion(states, mask, emb, fmask)


def _batches(examples: Sequence[Example], batch_size: int, rng: np.random.Generator,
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


def example_logits(runner: _Runner, batch_size: int) -> np.ndarray:
    """(N, num_labels) float32 logits over ``runner.examples`` (eval mode, no gradients)."""
    model = runner.model
    was_training = model.training
    model.eval()
    logits = np.zeros((len(runner.examples), model.config.num_labels), dtype=np.float32)
    with torch.no_grad():
        for idx in _batches(runner.examples, batch_size, np.random.default_rng(0), shuffle=False):
            logits[idx] = runner.logits(idx).numpy()
    model.train(was_training)
    return logits


def evaluate_examples(runner: _Runner, batch_size: int) -> tuple[np.ndarray, F1Report]:
    """Predicted labels (N,) and the F1 report over ``runner.examples``."""
    preds = example_logits(runner, batch_size).argmax(-1)
    gold = np.array([e.label for e in runner.examples])
    return preds, f1_report(gold, preds)


# --- optimisation --------------------------------------------------------------------------------

def _freeze(model: VL2E, opts: TrainOptions) -> int:
    """Set requires_grad; return the number of frozen text layers (the cache split)."""
    layers = encoder_layers(model.context_encoder) if opts.train_text_layers >= 0 else None
    for p in model.context_encoder.parameters():
        p.requires_grad = opts.train_text_layers < 0
    split = 0
    if layers is not None:
        n = min(opts.train_text_layers, len(layers))
        split = len(layers) - n
        for layer in list(layers)[split:]:
            for p in layer.parameters():
                p.requires_grad = True
    for p in model.vision_encoder.parameters():
        p.requires_grad = opts.train_face_encoder
    return split


def _param_groups(model: VL2E, opts: TrainOptions) -> list[dict[str, Any]]:
    pretrained, new = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (pretrained if name.startswith(("context_encoder.", "vision_encoder.")) else new).append(p)
    groups = []
    if pretrained:
        groups.append({"params": pretrained, "lr": opts.lr})
    if new:
        groups.append({"params": new, "lr": opts.lr_new})
    return groups


def _cosine_with_warmup(total: int, warmup: int):
    def factor(step: int) -> float:
        if warmup > 0 and step < warmup:
            return (step + 1) / warmup
        progress = (step - warmup) / max(1, total - warmup)
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))
    return factor


def _model_config(opts: TrainOptions, text_encoder: nn.Module, text_cfg: TextConfig) -> VL2EConfig:
    return VL2EConfig.for_text_encoder(
        text_encoder.config, variant=opts.variant, hidden=opts.hidden, heads=opts.heads, ffn=opts.ffn,
        vision_layers=opts.vision_layers, cross_layers=opts.cross_layers, dropout=opts.dropout,
        max_frames=opts.max_frames, text_max_tokens=opts.max_tokens, pad_id=text_cfg.pad_id)


# --- the run -------------------------------------------------------------------------------------

def train(opts: TrainOptions) -> TrainResult:
    """Train, keep the best dev model in ``opts.out`` (our checkpoint format), return the figures."""
    t_start = time.monotonic()
    torch.set_num_threads(max(1, opts.threads))
    out = Path(opts.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    work = out.with_name(out.name + ".tokenizer")
    meld_dir = Path(opts.meld_dir)

    resume_state = _read_state(state_path(out), opts) if opts.resume else None
    torch.manual_seed(opts.seed)
    np.random.seed(opts.seed)

    text_encoder = load_text_encoder(Path(opts.text_encoder_dir))
    text_cfg, tokenizer = text_config_for(Path(opts.text_encoder_dir), work, max_tokens=opts.max_tokens,
                                          hidden_size=int(text_encoder.config.hidden_size),
                                          context_turns=opts.context_turns)
    splits = {}
    for split in ("train", "dev"):
        dialogues = meld.read_split(meld_dir, split)
        if opts.limit_dialogues > 0:
            dialogues = dialogues[:opts.limit_dialogues]
        splits[split] = build_examples(dialogues, tokenizer, text_cfg)
        log.info("%s: %d utterances, mean %.1f tokens (training prompt, speaker names)", split,
                 len(splits[split]), float(np.mean([len(e.ids) for e in splits[split]])))

    config = _model_config(opts, text_encoder, text_cfg)
    model = VL2E(config, text_encoder=text_encoder)
    split_at = _freeze(model, opts)
    # MELD clip names repeat across splits (dia0_utt0 exists in train, dev and test): one folder
    # per split, <faces_dir>/<split>/<clip>.npz, as extract-faces writes them per split folder.
    faces: dict[str, FaceStore] = {}
    with_faces = 0
    if opts.faces_dir:
        for split, ex in splits.items():
            faces[split] = FaceStore(Path(opts.faces_dir) / split, FacePreprocess(max_frames=opts.max_frames))
            found = faces[split].count([e.key for e in ex])
            with_faces += found
            log.info("faces: %d of %d %s utterances have a face sequence", found, len(ex), split)
            if not opts.train_face_encoder:
                faces[split].cache_embeddings(model.vision_encoder, [e.key for e in ex])
    n_train = sum(p.numel() for p in model.parameters() if p.requires_grad)
    log.info("VL2E %s: %.1f M parameters, %.2f M trained (top %s text layers, face encoder %s)",
             config.variant, sum(p.numel() for p in model.parameters()) / 1e6, n_train / 1e6,
             "all" if opts.train_text_layers < 0 else opts.train_text_layers,
             "trained" if opts.train_face_encoder else "frozen")

    caches = {}
    if opts.train_text_layers >= 0:
        for split, ex in splits.items():
            caches[split] = TextStateCache(model.context_encoder, ex, split_at, config.pad_id,
                                           bf16=opts.bf16 and split == "train")
    # Dev picks the checkpoint, so it is evaluated in float32, the precision the bundle runs in:
    # bfloat16 moved dev weighted-F1 by up to 0.2, more than the gaps between candidate epochs.
    eval_opts = dataclasses.replace(opts, bf16=False)
    runners = {s: _Runner(model, opts if s == "train" else eval_opts, caches.get(s), ex, faces.get(s))
               for s, ex in splits.items()}

    optimizer = torch.optim.AdamW(_param_groups(model, opts), weight_decay=opts.weight_decay)
    steps_per_epoch = math.ceil(math.ceil(len(splits["train"]) / opts.batch_size) / opts.accumulation)
    total = steps_per_epoch * opts.epochs
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, _cosine_with_warmup(total, int(round(opts.warmup * total))))

    history: list[EpochRecord] = []
    best_f1, best_epoch, start_epoch = -1.0, 0, 0
    named_trainable = {n: p for n, p in model.named_parameters() if p.requires_grad}
    averaging = _Averaging()
    if resume_state is not None:
        model.load_state_dict(resume_state["model"])
        optimizer.load_state_dict(resume_state["optimizer"])
        scheduler.load_state_dict(resume_state["scheduler"])
        torch.set_rng_state(resume_state["rng_torch"])
        start_epoch = int(resume_state["epoch"])
        best_f1, best_epoch = float(resume_state["best_f1"]), int(resume_state["best_epoch"])
        history = [EpochRecord(**h) for h in resume_state["history"]]
        averaging = _Averaging.from_state(resume_state)
        log.info("resumed after epoch %d (best dev w-F1 %.2f at epoch %d)", start_epoch, best_f1, best_epoch)

    loss_fn = nn.CrossEntropyLoss()
    trainable = [p for p in model.parameters() if p.requires_grad]
    model.train()
    if opts.train_text_layers >= 0:
        # The cached bottom layers never run; keep the frozen face encoder in eval mode too.
        model.context_encoder.eval()
        for layer in runners["train"].top:
            layer.train()
    if not opts.train_face_encoder:
        model.vision_encoder.eval()
    labels = torch.tensor([e.label for e in splits["train"]])
    for epoch in range(start_epoch, opts.epochs):
        t0 = time.monotonic()
        batches = _batches(splits["train"], opts.batch_size, np.random.default_rng(opts.seed + epoch), True)
        running, seen = 0.0, 0
        optimizer.zero_grad(set_to_none=True)
        for b, idx in enumerate(batches):
            logits = runners["train"].logits(idx)
            loss = loss_fn(logits, labels[idx])
            (loss / opts.accumulation).backward()
            running += float(loss.detach()) * len(idx)
            seen += len(idx)
            if (b + 1) % opts.accumulation == 0 or b + 1 == len(batches):
                torch.nn.utils.clip_grad_norm_(trainable, opts.grad_clip)
                optimizer.step()
                scheduler.step()
                optimizer.zero_grad(set_to_none=True)
                step = (b + 1) // opts.accumulation
                if opts.log_every and step % opts.log_every == 0:
                    log.info("epoch %d step %d/%d: loss %.4f, lr %.2e, %.0f s", epoch + 1, step,
                             steps_per_epoch, running / seen, scheduler.get_last_lr()[-1],
                             time.monotonic() - t0)
        _, report = evaluate_examples(runners["dev"], max(opts.batch_size, 32))
        record = EpochRecord(epoch + 1, running / max(seen, 1), report.weighted_f1, report.accuracy,
                             report.per_class, scheduler.get_last_lr()[-1], time.monotonic() - t0)
        history.append(record)
        log.info("epoch %d/%d: train loss %.4f, dev w-F1 %.2f, acc %.2f (%.0f s)\n%s", epoch + 1,
                 opts.epochs, record.train_loss, report.weighted_f1, report.accuracy, record.seconds,
                 format_table(report, f"dev after epoch {epoch + 1}"))
        if report.weighted_f1 > best_f1:
            best_f1, best_epoch = report.weighted_f1, epoch + 1
            _save_best(out, model, opts, text_cfg, history, best_epoch, best_f1)
        if opts.averaged_epochs and epoch + 1 > opts.epochs - opts.averaged_epochs:
            averaging.add(epoch + 1, named_trainable)
        _write_state(state_path(out), model, optimizer, scheduler, opts, epoch + 1, best_f1, best_epoch,
                     history, averaging)
        if opts.stop_after_epochs and epoch + 1 - start_epoch >= opts.stop_after_epochs:
            log.info("stopping after epoch %d as asked (resume with --resume)", epoch + 1)
            break
    if not out.is_file():
        raise TrainError("no epoch ran (resumed a finished run without a checkpoint?)")
    finished = bool(history) and history[-1].epoch == opts.epochs
    if finished and opts.averaged_epochs and averaging.record is None:
        averaging.evaluate(named_trainable, runners["dev"], max(opts.batch_size, 32), best_f1)
        record = averaging.record
        log.info("mean of the weights after epochs %s: dev w-F1 %.2f, acc %.2f (best single epoch %d: "
                 "%.2f) -> %s\n%s", record.epochs, record.dev_weighted_f1, record.dev_accuracy, best_epoch,
                 best_f1, "kept" if record.kept else "not kept",
                 format_table(averaging.report, "dev, mean of epochs " + ", ".join(map(str, record.epochs))))
        if record.kept:  # the model holds the mean (evaluate loaded it)
            best_f1, best_epoch = record.dev_weighted_f1, record.epochs[-1]
            _save_best(out, model, opts, text_cfg, history, best_epoch, best_f1, record)
        averaging.restore(named_trainable)  # the state keeps the last epoch's weights (resume goes on from them)
        _write_state(state_path(out), model, optimizer, scheduler, opts, history[-1].epoch, best_f1,
                     best_epoch, history, averaging)
    seconds = time.monotonic() - t_start
    result = TrainResult(str(out), best_epoch, best_f1, history, seconds, with_faces, averaging.record)
    log.info("done in %.0f s: best dev w-F1 %.2f (%s) -> %s", seconds, best_f1, result.best_model, out)
    return result


class _Averaging:
    """Running sum of the trained weights at the ends of the last epochs (checkpoint averaging)."""

    def __init__(self, epochs: Optional[list[int]] = None, sums: Optional[dict[str, torch.Tensor]] = None,
                 record: Optional[AverageRecord] = None) -> None:
        self.epochs = list(epochs or [])
        self.sums = dict(sums or {})
        self.record = record
        self.report: Optional[F1Report] = None  # set by evaluate (not kept in the state)
        self._final: dict[str, torch.Tensor] = {}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> "_Averaging":
        data = state.get("average") or {}
        record = data.get("record")
        return cls(data.get("epochs"), data.get("sums"), AverageRecord(**record) if record else None)

    def to_state(self) -> dict[str, Any]:
        record = json.loads(json.dumps(dataclasses.asdict(self.record))) if self.record else None
        return {"epochs": list(self.epochs), "sums": self.sums, "record": record}

    def add(self, epoch: int, params: dict[str, nn.Parameter]) -> None:
        with torch.no_grad():
            for name, p in params.items():
                value = p.detach().float()
                self.sums[name] = self.sums[name] + value if name in self.sums else value.clone()
        self.epochs.append(epoch)

    def mean(self, name: str) -> torch.Tensor:
        return self.sums[name] / len(self.epochs)

    def load_mean(self, params: dict[str, nn.Parameter]) -> None:
        with torch.no_grad():
            for name, p in params.items():
                p.copy_(self.mean(name).to(p.dtype))

    def evaluate(self, params: dict[str, nn.Parameter], dev: _Runner, batch_size: int, best_f1: float) -> None:
        """Load the mean into ``params`` and evaluate it on dev (the live weights are kept aside
        for ``restore``)."""
        missing = sorted(set(params) - set(self.sums))
        if missing:
            raise TrainError(f"checkpoint averaging: no sum for {missing[:3]} (state from another run?)")
        self._final = {n: p.detach().clone() for n, p in params.items()}
        self.load_mean(params)
        _, report = evaluate_examples(dev, batch_size)
        self.report = report
        self.record = AverageRecord(list(self.epochs), report.weighted_f1, report.accuracy,
                                    dict(report.per_class), report.weighted_f1 > best_f1)

    def restore(self, params: dict[str, nn.Parameter]) -> None:
        with torch.no_grad():
            for name, value in self._final.items():
                params[name].copy_(value)
        self._final = {}


def _save_best(out: Path, model: VL2E, opts: TrainOptions, text_cfg: TextConfig,
               history: list[EpochRecord], best_epoch: int, best_f1: float,
               average: Optional[AverageRecord] = None) -> None:
    extra = {"training": {"options": dataclasses.asdict(opts), "best_epoch": best_epoch,
                          "best_dev_weighted_f1": best_f1, "best_model": describe_best(best_epoch, average),
                          "average": dataclasses.asdict(average) if average else None,
                          "history": [dataclasses.asdict(h) for h in history],
                          "text_config": dataclasses.asdict(text_cfg), "labels": list(LABELS),
                          "torch": str(torch.__version__)}}
    # JSON round trip: only plain types reach the file (weights_only loading refuses str subclasses).
    save_checkpoint(out, model, extra=json.loads(json.dumps(extra)))


def _write_state(path: Path, model: VL2E, optimizer: torch.optim.Optimizer, scheduler: Any,
                 opts: TrainOptions, epoch: int, best_f1: float, best_epoch: int,
                 history: list[EpochRecord], averaging: _Averaging) -> None:
    sched = scheduler.state_dict()  # plain data: lr_lambdas holds None for plain functions
    payload = {"format": STATE_FORMAT, "epoch": epoch, "best_f1": best_f1, "best_epoch": best_epoch,
               "history": [dataclasses.asdict(h) for h in history],
               "options": json.loads(json.dumps(dataclasses.asdict(opts))),
               "model": {k: v.detach().clone() for k, v in model.state_dict().items()},
               "optimizer": optimizer.state_dict(), "scheduler": sched,
               "rng_torch": torch.get_rng_state(), "average": averaging.to_state()}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    log.info("training state after epoch %d -> %s", epoch, path)


# Options that may differ on resume (they do not change what is computed).
_RESUME_FREE = ("resume", "log_every", "threads", "command", "out", "stop_after_epochs")


def _read_state(path: Path, opts: TrainOptions) -> dict[str, Any]:
    if not path.is_file():
        raise TrainError(f"--resume: no training state {path}")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise TrainError(f"{path}: not a training-state file")
    # An option newer than the state file is read as its default (what that run did without it).
    stored = {f.name: f.default for f in dataclasses.fields(TrainOptions)} | dict(state["options"])
    current = dataclasses.asdict(opts)
    diff = sorted(k for k in current if k not in _RESUME_FREE and stored.get(k) != current[k])
    if diff:
        raise TrainError(f"{path}: options differ from the stored run: "
                         + ", ".join(f"{k} {stored.get(k)!r} -> {current[k]!r}" for k in diff))
    return state
