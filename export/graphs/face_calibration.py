"""Real face-encoder inputs from several people, and BatchNorm statistics re-estimated on them.

A randomly initialised InceptionResnetV1 (default and paper-size bundles) keeps BatchNorm's
initial running statistics (mean 0, variance 1), which match no real activation: its outputs
then hardly depend on the face, and an int8 gate measured against such an encoder says nothing.
Re-estimating the running statistics on real face crops makes the random encoder respond to the
face it sees (it stays untrained, and the manifest says so), so that the int8 gate is honest.

Faces: the astronaut and the cameraman (scikit-image's two face photos, found with the torch
MTCNN) cropped with jitter as frames of one utterance would be, and the 100 LFW faces of
``skimage.data.lfw_subset()`` (25x25 grey crops of different people, enlarged to the crop size
as the runtime enlarges a small face). Two disjoint sets: "fit" (BatchNorm statistics and int8
calibration: astronaut, LFW faces 0-59) and "gate" (cameraman, LFW faces 60-99).
"""

from __future__ import annotations

import logging
from typing import Literal, Sequence

import numpy as np
import torch
from torch import nn

from ugotme.runtime.bundle.manifest import FacePreprocess

from ugotme.export.graphs.onnx_io import ExportError

log = logging.getLogger(__name__)

FaceSet = Literal["fit", "gate"]
LFW_FACES = 100  # lfw_subset(): the first 100 images are faces, the last 100 are not
LFW_FIT = 60  # LFW faces [0, 60) fit, [60, 100) gate
JITTER_CROPS = 12  # jittered crops per photo face (frames of one utterance)
BN_BATCH = 16
BN_NOTE = ("random weights with BatchNorm running statistics re-estimated on real face crops "
           "(astronaut photo, 60 LFW faces): not degenerate, still untrained")


def face_inputs(which: FaceSet, face: FacePreprocess | None = None, seed: int = 0) -> np.ndarray:
    """(N, 3, S, S) float32: crops as the runtime makes them under ``face`` (default
    ``FacePreprocess()``), and for neutral normalisation also their deltas to the person's first
    crop (one jittered copy of each LFW face plays the second frame). ``which``: "fit" or "gate"."""
    from ugotme.runtime.vision.face_preprocess import FacePreprocessor, NeutralNormaliser

    from ugotme.export.models.mtcnn_torch import TorchMTCNN

    if which not in ("fit", "gate"):
        raise ValueError(f"face set {which!r} not in ('fit', 'gate')")
    face = face or FacePreprocess()
    pre = FacePreprocessor(face)
    rng = np.random.default_rng(seed + (0 if which == "fit" else 1))
    photo = _photo(which)
    boxes = TorchMTCNN().detect(photo)[0]
    if len(boxes) == 0:
        raise ExportError(f"no face found in the {which} photo")
    people: list[np.ndarray] = [np.stack([pre.preprocess(photo, box, channel_order="RGB")
                                          for box in _jittered(boxes[0], JITTER_CROPS, rng)])]
    lfw = _lfw_faces()
    for img in (lfw[:LFW_FIT] if which == "fit" else lfw[LFW_FIT:]):
        h, w = img.shape[:2]
        crops = [pre.preprocess(img, box, channel_order="RGB")
                 for box in _jittered((0.0, 0.0, float(w), float(h)), 2, rng, shift=0.04, scales=(0.8, 0.92))]
        people.append(np.stack(crops))
    out = [np.concatenate(people)]
    if face.neutral_normalisation != "none":
        for crops in people:  # each person's later crops relative to its first (the neutral)
            out.append(NeutralNormaliser(face).apply(crops)[1:])
    faces = np.ascontiguousarray(np.concatenate(out), dtype=np.float32)
    log.debug("%s face inputs: %s", which, faces.shape)
    return faces


def describe(which: FaceSet) -> str:
    """What ``face_inputs(which)`` holds, in words (for gate records)."""
    photo = "astronaut" if which == "fit" else "cameraman"
    lfw = f"LFW faces {0 if which == 'fit' else LFW_FIT}-{LFW_FIT - 1 if which == 'fit' else LFW_FACES - 1}"
    return (f"real faces ({which} set): {photo} photo ({JITTER_CROPS} jittered crops) and {lfw} of "
            "skimage.data.lfw_subset(), crops and neutral deltas")


def reestimate_batchnorm(model: nn.Module, faces: np.ndarray, batch: int = BN_BATCH) -> int:
    """Replace every BatchNorm's running mean/variance by their average over ``faces`` (N, 3, S, S)
    float32 (weights and affine parameters unchanged; the model is left in eval mode). Returns the
    number of BatchNorm layers updated."""
    norms = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    if not norms:
        return 0
    if len(faces) < 2:
        raise ExportError("BatchNorm re-estimation needs at least 2 faces")
    momenta = [m.momentum for m in norms]
    model.eval()
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative average over all batches
        m.train()
    try:
        with torch.no_grad():
            # near-equal batches of at least 2 (BatchNorm1d refuses a batch of one in train mode)
            for chunk in np.array_split(faces, max(1, len(faces) // batch)):
                model(torch.from_numpy(np.ascontiguousarray(chunk)))
    finally:
        for m, momentum in zip(norms, momenta):
            m.momentum = momentum
        model.eval()
    log.info("BatchNorm running statistics re-estimated on %d real face inputs (%d layers)",
             len(faces), len(norms))
    return len(norms)


def embedding_spread(embeddings: np.ndarray) -> float:
    """Median L2 distance between the embeddings of different inputs (N, D): how much the encoder's
    output depends on its input (near 0 for a degenerate encoder)."""
    e = np.asarray(embeddings, np.float64)
    d = np.sqrt(np.maximum(((e[:, None] - e[None]) ** 2).sum(-1), 0))
    return float(np.median(d[np.triu_indices(len(e), 1)]))


def _photo(which: FaceSet) -> np.ndarray:
    try:
        from skimage import data
    except ImportError as exc:
        raise ExportError("the real-face inputs need scikit-image (skimage.data)") from exc
    img = data.astronaut() if which == "fit" else data.camera()
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    return np.ascontiguousarray(img[:, :, :3].astype(np.uint8))


def _lfw_faces() -> list[np.ndarray]:
    from skimage import data

    grey = data.lfw_subset()[:LFW_FACES]  # (100, 25, 25) float in [0, 1]
    return [np.ascontiguousarray(np.repeat((g * 255).round().astype(np.uint8)[:, :, None], 3, axis=2))
            for g in grey]


def _jittered(box: Sequence[float], count: int, rng: np.random.Generator,
              shift: float = 0.08, scales: tuple[float, float] = (0.92, 1.1)
              ) -> list[tuple[float, float, float, float]]:
    """``count`` boxes: the box itself, then shifted by up to ``shift`` of its size and scaled by
    a factor in ``scales`` (an LFW image is all face: its second crop must lie inside it, or the
    clipped crop would equal the first and the delta would be zero)."""
    x1, y1, x2, y2 = (float(v) for v in box[:4])
    out = [(x1, y1, x2, y2)]
    for _ in range(count - 1):
        dx, dy = rng.uniform(-shift, shift, 2) * (x2 - x1)
        s = rng.uniform(*scales)
        cx, cy = (x1 + x2) / 2 + dx, (y1 + y2) / 2 + dy
        hw, hh = s * (x2 - x1) / 2, s * (y2 - y1) / 2
        out.append((cx - hw, cy - hh, cx + hw, cy + hh))
    return out
