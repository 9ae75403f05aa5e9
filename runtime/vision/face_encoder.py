"""The face encoder graph: neutral-normalised face batches -> face embeddings."""

from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor
from typing import Optional

import numpy as np
import onnxruntime as ort

from ugotme.runtime.errors import ManifestError
from ugotme.runtime.vision.yield_point import NO_YIELD, YieldPoint
from ugotme.runtime.bundle.manifest import GraphSpec

log = logging.getLogger(__name__)


class FaceEncoder:
    """Thin wrapper over the bundle's ``face_encoder`` session (names from the manifest).

    Input (N, 3, S, S) float32 in the manifest's FacePreprocess layout (channel order, scaling;
    neutral deltas in [-2, 2] with ``delta_first_face``), output (N, D) float32 embeddings
    (D = 512 for InceptionResnetV1). Large batches are run in chunks of ``max_batch``; with
    ``threads=2`` (or when its yield point says a turn waits on this batch) each chunk is split between the
    calling thread and a helper thread, both running the one session: both cores, no second copy
    of the weights.
    """

    def __init__(self, session: ort.InferenceSession, spec: GraphSpec, max_batch: int = 16,
                 yield_point: YieldPoint = NO_YIELD) -> None:
        if len(spec.inputs) != 1 or len(spec.outputs) != 1:
            raise ManifestError(f"face_encoder: expected 1 input and 1 output, manifest has "
                                f"{spec.input_names} -> {spec.output_names}")
        self.session = session
        self.input = spec.inputs[0].name
        self.output = spec.outputs[0].name
        self.face_shape = tuple(int(d) for d in spec.inputs[0].shape[1:])
        self.dim = int(spec.outputs[0].shape[-1])
        self.max_batch = max(1, int(max_batch))
        self._yield = yield_point  # before each batch: the vision worker may park there for a turn
        self._helper: Optional[ThreadPoolExecutor] = None  # the second thread of a split batch

    def encode(self, faces: np.ndarray, threads: int = 1) -> np.ndarray:
        """faces (N, 3, S, S) float32 -> embeddings (N, D) float32; N == 0 gives (0, D).
        ``threads`` 2: each chunk split over two threads (see the class docstring)."""
        if faces.ndim != 4 or tuple(faces.shape[1:]) != self.face_shape or faces.dtype != np.float32:
            raise ValueError(f"faces must be (N, {self.face_shape}) float32, got {faces.shape} {faces.dtype}")
        n = len(faces)
        if n == 0:
            return np.zeros((0, self.dim), np.float32)
        parts = []
        for i in range(0, n, self.max_batch):
            self._yield.pause_here(in_encode=True)
            batch = np.ascontiguousarray(faces[i:i + self.max_batch])
            split = len(batch) > 1 and (threads > 1 or self._yield.hurried())
            parts.append(self._run_split(batch) if split else self._run(batch))
        return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=0)

    def _run(self, batch: np.ndarray) -> np.ndarray:
        return self.session.run([self.output], {self.input: batch})[0]

    def _run_split(self, batch: np.ndarray) -> np.ndarray:
        """One chunk in two halves: the second on the helper thread, the first here."""
        half = (len(batch) + 1) // 2
        if self._helper is None:
            self._helper = ThreadPoolExecutor(1, thread_name_prefix="ugotme-face-encode")
        second = self._helper.submit(self._run, batch[half:])
        try:
            first = self._run(batch[:half])
        finally:
            rest = second.result()  # waits for the helper; re-raises its error here
        return np.concatenate([first, rest])

    def close(self) -> None:
        """Stop the helper thread of split batches (if one was started)."""
        if self._helper is not None:
            self._helper.shutdown(wait=True)
            self._helper = None

