"""The text encoder graph: token ids and mask -> all token states (no pooling, as VL2E).

Where the bundle says a row's pad positions all get one state (``TextConfig.pad_states`` "shared",
measured at export: RoBERTa numbers every pad ``padding_idx`` and masks it as a key), a padded row is
run as its real tokens plus one pad and that pad's state is copied to every pad position: the same
numbers as the padded run for a fraction of the work (exact padding pads 256 tokens).
"""

from __future__ import annotations

import logging
from typing import Optional

import numpy as np
import onnxruntime as ort

from ugotme.runtime.errors import ManifestError
from ugotme.runtime.bundle.manifest import PAD_STATES_SHARED, GraphSpec, TextConfig

log = logging.getLogger(__name__)


class TextEncoder:
    """Thin wrapper over the bundle's ``text_encoder`` session (names from the manifest).

    input_ids, attention_mask (B, T) int64 (mask = ids != pad_id) -> hidden_states (B, T, H) float32.
    """

    def __init__(self, session: ort.InferenceSession, spec: GraphSpec, text: TextConfig) -> None:
        if len(spec.inputs) != 2 or len(spec.outputs) != 1:
            raise ManifestError(f"text_encoder: expected 2 inputs and 1 output, manifest has "
                                f"{spec.input_names} -> {spec.output_names}")
        self.session = session
        self.ids_name, self.mask_name = spec.input_names
        self.output = spec.outputs[0].name
        self.hidden = int(spec.outputs[0].shape[-1]) if isinstance(spec.outputs[0].shape[-1], int) else None
        self.pad_id = text.pad_id
        self.shared_pad_states = text.pad_states == PAD_STATES_SHARED

    def encode(self, ids: np.ndarray, mask: np.ndarray, run_options: Optional[ort.RunOptions] = None) -> np.ndarray:
        """ids, mask (B, T) int64, right-padded, mask = ids != pad_id -> (B, T, H) float32
        (``run_options``: lets another thread cancel the run with ``terminate``). Other inputs are a
        ValueError: the fused int8 graphs count a row's real keys from the left."""
        if ids.ndim != 2 or ids.shape != mask.shape or ids.dtype != np.int64 or mask.dtype != np.int64:
            raise ValueError(f"ids and mask must be (B, T) int64, got {ids.shape} {ids.dtype} / "
                             f"{mask.shape} {mask.dtype}")
        real = ids != self.pad_id
        if not np.array_equal(mask, real):
            raise ValueError(f"attention_mask must be ids != pad id {self.pad_id} (as the reference computes it)")
        counts = real.sum(axis=1)
        if not np.array_equal(real, np.arange(ids.shape[1]) < counts[:, None]):
            raise ValueError("rows must be right-padded (real tokens first)")
        width = int(counts.max(initial=0)) + 1  # every row keeps at least one pad
        if not self.shared_pad_states or width >= ids.shape[1]:
            return self._run(ids, mask, run_options)
        short = self._run(np.ascontiguousarray(ids[:, :width]), np.ascontiguousarray(mask[:, :width]), run_options)
        out = np.empty((*ids.shape, short.shape[-1]), short.dtype)
        out[:, :width] = short
        out[:, width:] = short[np.arange(len(counts)), counts][:, None, :]  # each row's pad state
        return out

    def _run(self, ids: np.ndarray, mask: np.ndarray, run_options: Optional[ort.RunOptions]) -> np.ndarray:
        return self.session.run([self.output], {self.ids_name: ids, self.mask_name: mask}, run_options)[0]
