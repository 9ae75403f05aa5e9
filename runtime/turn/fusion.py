"""The fusion graph (VL2E's cross-modal transformer and head) and the padding it expects.

Padding follows ``FusionConfig.padding``:
  * "exact": text to ``text_tokens`` tokens and faces to ``max_frames`` slots, as in training
    (the reference variant's logits depend on the amount of padding, so exact reproduces them);
  * "dynamic": the real lengths (at least one face slot, masked out when there is no face).
Padded face slots are zeros with face_mask 0; a turn without a face has face_mask all zero.
"""

from __future__ import annotations

import logging

import numpy as np
import onnxruntime as ort

from ugotme.runtime.errors import ManifestError
from ugotme.runtime.bundle.manifest import FusionConfig, GraphSpec

log = logging.getLogger(__name__)


def softmax(logits: np.ndarray) -> np.ndarray:
    """(B, C) float -> (B, C) float64 probabilities (numerically stable)."""
    z = np.asarray(logits, np.float64)
    z = z - z.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


def pad_faces(embeddings: np.ndarray, cfg: FusionConfig) -> tuple[np.ndarray, np.ndarray]:
    """(N, D) float32 face embeddings of one turn -> face_embeddings (1, F, D) float32, face_mask
    (1, F) int64. F = cfg.max_frames ("exact") or max(N, 1) ("dynamic"). N > max_frames is an error."""
    n, d = embeddings.shape
    if n > cfg.max_frames:
        raise ValueError(f"{n} face embeddings exceed max_frames={cfg.max_frames}")
    slots = cfg.max_frames if cfg.padding == "exact" else max(n, 1)
    faces = np.zeros((1, slots, d), np.float32)
    mask = np.zeros((1, slots), np.int64)
    faces[0, :n] = embeddings
    mask[0, :n] = 1
    return faces, mask


class Fusion:
    """Thin wrapper over the bundle's ``fusion`` session (names from the manifest).

    text_states (B, T, H) float32, text_mask (B, T) int64, face_embeddings (B, F, D) float32,
    face_mask (B, F) int64 -> logits (B, 7) float32 in LABELS order.
    """

    def __init__(self, session: ort.InferenceSession, spec: GraphSpec, cfg: FusionConfig) -> None:
        if len(spec.inputs) != 4 or len(spec.outputs) != 1:
            raise ManifestError(f"fusion: expected 4 inputs and 1 output, manifest has "
                                f"{spec.input_names} -> {spec.output_names}")
        self.session = session
        self.cfg = cfg
        self.names = spec.input_names
        self.output = spec.outputs[0].name

    def logits(self, text_states: np.ndarray, text_mask: np.ndarray, face_embeddings: np.ndarray,
               face_mask: np.ndarray) -> np.ndarray:
        feeds = dict(zip(self.names, (text_states, text_mask, face_embeddings, face_mask)))
        return self.session.run([self.output], feeds)[0]
