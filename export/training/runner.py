"""The forward a training step runs, and evaluation over a split.

``Runner`` goes from the cached text states (or the ids, without a cache) through the trainable
top text layers and the fusion head to the logits; ``example_logits`` and ``evaluate_examples`` run
it over all of a split's examples in eval mode (training's dev selection and ``ugotme calibrate``).
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
import torch

from ugotme.metrics import F1Report, f1_report
from ugotme.export.training.data import (Example, FaceStore, TextStateCache, bf16_autocast, encoder_layers,
                                         index_batches, pad_ids)
from ugotme.export.training.options import TrainOptions
from ugotme.export.models.vl2e import VL2E

__all__ = ["Runner", "additive_mask", "example_logits", "evaluate_examples"]


def additive_mask(mask: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """(B, T) 0/1 -> (B, 1, 1, T) additive mask as HF eager attention expects."""
    return (1.0 - mask[:, None, None, :].to(dtype)) * torch.finfo(dtype).min


class Runner:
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
        pad_to = self.opts.model.text_max_tokens if self.exact else None
        with bf16_autocast(self.opts.bf16):
            if self.cache is None:
                ids, mask = pad_ids([self.examples[i].ids for i in indices], cfg.pad_id, pad_to)
                states = self.model.text_states(ids, mask)
            else:
                states, mask = self.cache.batch(indices, pad_to)
                if self.top:
                    add = additive_mask(mask, states.dtype)
                    for layer in self.top:
                        states = layer(states, add)
        states = states.float()
        frames = self.opts.model.max_frames if self.exact else None
        if self.faces is None:
            f = frames or 1
            emb = torch.zeros(len(indices), f, cfg.face_dim)
            fmask = torch.zeros(len(indices), f, dtype=torch.int64)
        else:
            encoder = self.model.vision_encoder if self.opts.train_face_encoder else None
            with bf16_autocast(self.opts.bf16):
                emb, fmask = self.faces.batch([self.examples[i].key for i in indices], encoder,
                                              cfg.face_dim, frames)
            emb = emb.float()
        return self.fusion(states, mask, emb, fmask)


def example_logits(runner: Runner, batch_size: int) -> np.ndarray:
    """(N, num_labels) float32 logits over ``runner.examples`` (eval mode, no gradients)."""
    model = runner.model
    was_training = model.training
    model.eval()
    logits = np.zeros((len(runner.examples), model.config.num_labels), dtype=np.float32)
    with torch.no_grad():
        for idx in index_batches(runner.examples, batch_size, np.random.default_rng(0), shuffle=False):
            logits[idx] = runner.logits(idx).numpy()
    model.train(was_training)
    return logits


def evaluate_examples(runner: Runner, batch_size: int) -> tuple[np.ndarray, F1Report]:
    """Predicted labels (N,) and the F1 report over ``runner.examples``."""
    preds = example_logits(runner, batch_size).argmax(-1)
    gold = np.array([e.label for e in runner.examples])
    return preds, f1_report(gold, preds)
