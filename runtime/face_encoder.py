"""The face encoder graph: neutral-normalised face batches -> face embeddings."""

from __future__ import annotations

import logging
from typing import Callable

import numpy as np
import onnxruntime as ort

from .errors import ManifestError
from .manifest import GraphSpec

log = logging.getLogger(__name__)


class FaceEncoder:
    """Thin wrapper over the bundle's ``face_encoder`` session (names from the manifest).

    Input (N, 3, S, S) float32 in the manifest's FacePreprocess layout (channel order, scaling;
    neutral deltas in [-2, 2] with ``delta_first_face``), output (N, D) float32 embeddings
    (D = 512 for InceptionResnetV1). Large batches are run in chunks of ``max_batch``.
    """

    def __init__(self, session: ort.InferenceSession, spec: GraphSpec, max_batch: int = 16) -> None:
        if len(spec.inputs) != 1 or len(spec.outputs) != 1:
            raise ManifestError(f"face_encoder: expected 1 input and 1 output, manifest has "
                                f"{spec.input_names} -> {spec.output_names}")
        self.session = session
        self.input = spec.inputs[0].name
        self.output = spec.outputs[0].name
        self.face_shape = tuple(int(d) for d in spec.inputs[0].shape[1:])
        self.dim = int(spec.outputs[0].shape[-1])
        self.max_batch = max(1, int(max_batch))
        # called before each batch so the vision worker can yield to a turn between batches
        self.checkpoint: Callable[[], None] = _no_checkpoint

    def encode(self, faces: np.ndarray) -> np.ndarray:
        """faces (N, 3, S, S) float32 -> embeddings (N, D) float32; N == 0 gives (0, D)."""
        if faces.ndim != 4 or tuple(faces.shape[1:]) != self.face_shape or faces.dtype != np.float32:
            raise ValueError(f"faces must be (N, {self.face_shape}) float32, got {faces.shape} {faces.dtype}")
        n = len(faces)
        if n == 0:
            return np.zeros((0, self.dim), np.float32)
        parts = []
        for i in range(0, n, self.max_batch):
            self.checkpoint()
            batch = np.ascontiguousarray(faces[i:i + self.max_batch])
            parts.append(self.session.run([self.output], {self.input: batch})[0])
        return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=0)


def _no_checkpoint() -> None:
    """The default checkpoint: nothing to yield to."""
