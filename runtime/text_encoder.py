"""The text encoder graph: token ids and mask -> all token states (no pooling, as VL2E)."""

from __future__ import annotations

import logging
from typing import Optional

import numpy as np
import onnxruntime as ort

from .errors import ManifestError
from .manifest import GraphSpec

log = logging.getLogger(__name__)


class TextEncoder:
    """Thin wrapper over the bundle's ``text_encoder`` session (names from the manifest).

    input_ids, attention_mask (B, T) int64 (mask = ids != pad_id) -> hidden_states (B, T, H) float32.
    """

    def __init__(self, session: ort.InferenceSession, spec: GraphSpec) -> None:
        if len(spec.inputs) != 2 or len(spec.outputs) != 1:
            raise ManifestError(f"text_encoder: expected 2 inputs and 1 output, manifest has "
                                f"{spec.input_names} -> {spec.output_names}")
        self.session = session
        self.ids_name, self.mask_name = spec.input_names
        self.output = spec.outputs[0].name
        self.hidden = int(spec.outputs[0].shape[-1]) if isinstance(spec.outputs[0].shape[-1], int) else None

    def encode(self, ids: np.ndarray, mask: np.ndarray, run_options: Optional[ort.RunOptions] = None) -> np.ndarray:
        """ids, mask (B, T) int64 -> (B, T, H) float32 (``run_options``: lets another thread cancel
        the run with ``terminate``)."""
        if ids.ndim != 2 or ids.shape != mask.shape or ids.dtype != np.int64 or mask.dtype != np.int64:
            raise ValueError(f"ids and mask must be (B, T) int64, got {ids.shape} {ids.dtype} / "
                             f"{mask.shape} {mask.dtype}")
        return self.session.run([self.output], {self.ids_name: ids, self.mask_name: mask}, run_options)[0]
