"""The MTCNN cascade in PyTorch eager mode, facenet-pytorch style (our code, torch ops only).

It follows facenet-pytorch's ``detect_face`` step by step (same pyramid, same rounding, same
"Union" NMS for P- and R-Net and "Min" NMS for the O-Net stage, same box regression with and
without the +1), so that it can serve as

* the parity reference of the torch-free runtime cascade (``ugotme.runtime``), stage by stage via
  :meth:`TorchMTCNN.trace`, and
* the PyTorch baseline in benchmarks.

All constants come from :class:`ugotme.runtime.bundle.manifest.DetectorConfig`; crop sizes come from the
declared R-/O-Net graph signatures.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from ugotme.runtime.errors import UGotMeError
from ugotme.runtime.bundle.manifest import ROLE_ONET, ROLE_RNET, DetectorConfig, graph_signature

from ugotme.export.models.mtcnn_nets import ONet, PNet, RNet, load_mtcnn_nets

log = logging.getLogger(__name__)

RNET_SIZE = int(graph_signature(ROLE_RNET).inputs[0].shape[-1])  # 24
ONET_SIZE = int(graph_signature(ROLE_ONET).inputs[0].shape[-1])  # 48


class ImageFormatError(UGotMeError, ValueError):
    """The image is not an (H, W, 3) uint8 RGB array."""


@dataclass
class Detections:
    """Faces of one image, largest box first (as facenet-pytorch's ``MTCNN.detect``).

    boxes (N, 4) float32 x1, y1, x2, y2 in pixels; probs (N,) float32; landmarks (N, 5, 2) float32
    (x, y) for left eye, right eye, nose, left and right mouth corner.
    """

    boxes: np.ndarray
    probs: np.ndarray
    landmarks: np.ndarray


@dataclass
class CascadeTrace:
    """What each stage saw and produced (normalised float32 NCHW RGB inputs)."""

    scales: list[float] = field(default_factory=list)
    pyramid: list[torch.Tensor] = field(default_factory=list)  # each (1, 3, h, w)
    rnet_crops: torch.Tensor = field(default_factory=lambda: torch.zeros(0, 3, RNET_SIZE, RNET_SIZE))
    onet_crops: torch.Tensor = field(default_factory=lambda: torch.zeros(0, 3, ONET_SIZE, ONET_SIZE))
    stage1_boxes: torch.Tensor = field(default_factory=lambda: torch.zeros(0, 5))  # after P-Net + rerec
    stage2_boxes: torch.Tensor = field(default_factory=lambda: torch.zeros(0, 5))  # after R-Net + rerec
    detections: Detections | None = None


# --- box helpers (float32 torch tensors, rows x1, y1, x2, y2[, score]) ---------------------------

def nms(boxes: torch.Tensor, scores: torch.Tensor, threshold: float, mode: str = "union") -> torch.Tensor:
    """Greedy NMS; indices kept, highest score first.

    "union": IoU without the +1 pixel convention, suppress IoU > threshold (torchvision's nms).
    "min": intersection over the smaller area with +1 pixel areas, suppress > threshold
    (facenet-pytorch's numpy NMS used after O-Net).
    """
    n = boxes.shape[0]
    if n == 0:
        return torch.zeros(0, dtype=torch.long)
    order = torch.sort(scores, descending=True, stable=True).indices
    b = boxes[order]
    x1, y1, x2, y2 = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    one = 1.0 if mode == "min" else 0.0
    area = (x2 - x1 + one) * (y2 - y1 + one)
    iw = torch.clamp(torch.minimum(x2[:, None], x2[None, :]) - torch.maximum(x1[:, None], x1[None, :]) + one, min=0)
    ih = torch.clamp(torch.minimum(y2[:, None], y2[None, :]) - torch.maximum(y1[:, None], y1[None, :]) + one, min=0)
    inter = iw * ih
    if mode == "min":
        overlap = inter / torch.minimum(area[:, None], area[None, :])
    elif mode == "union":
        overlap = inter / (area[:, None] + area[None, :] - inter)
    else:
        raise ValueError(f"nms mode {mode!r}: expected 'union' or 'min'")
    suppress = overlap > threshold
    removed = torch.zeros(n, dtype=torch.bool)
    keep = []
    for i in range(n):
        if removed[i]:
            continue
        keep.append(i)
        removed |= suppress[i]  # rows before i are already decided, so marking them is harmless
    return order[torch.tensor(keep, dtype=torch.long)]


def square(boxes: torch.Tensor) -> torch.Tensor:
    """Make boxes square around their centre (side = longer side, no +1)."""
    out = boxes.clone()
    w = boxes[:, 2] - boxes[:, 0]
    h = boxes[:, 3] - boxes[:, 1]
    side = torch.maximum(w, h)
    out[:, 0] = boxes[:, 0] + w * 0.5 - side * 0.5
    out[:, 1] = boxes[:, 1] + h * 0.5 - side * 0.5
    out[:, 2] = out[:, 0] + side
    out[:, 3] = out[:, 1] + side
    return out


def regress(boxes: torch.Tensor, reg: torch.Tensor) -> torch.Tensor:
    """Apply R-/O-Net box offsets (relative to the +1 pixel width/height)."""
    out = boxes.clone()
    w = boxes[:, 2] - boxes[:, 0] + 1
    h = boxes[:, 3] - boxes[:, 1] + 1
    out[:, 0] = boxes[:, 0] + reg[:, 0] * w
    out[:, 1] = boxes[:, 1] + reg[:, 1] * h
    out[:, 2] = boxes[:, 2] + reg[:, 2] * w
    out[:, 3] = boxes[:, 3] + reg[:, 3] * h
    return out


def crop_windows(boxes: torch.Tensor, width: int, height: int) -> np.ndarray:
    """Integer crop windows (x0, y0, x1, y1), 0-based half-open, clipped to the image.

    facenet truncates towards zero, clips x, y to >= 1 and x2, y2 to <= W, H, then slices
    ``[y - 1:y2, x - 1:x2]``; the same windows are returned here.
    """
    b = torch.trunc(boxes[:, :4]).to(torch.int32).numpy().astype(np.int64)
    x0 = np.maximum(b[:, 0], 1) - 1
    y0 = np.maximum(b[:, 1], 1) - 1
    x1 = np.minimum(b[:, 2], width)
    y1 = np.minimum(b[:, 3], height)
    return np.stack([x0, y0, x1, y1], axis=1)


class TorchMTCNN:
    """MTCNN face detector with facenet-pytorch's default settings, in PyTorch eager mode."""

    def __init__(self, nets: tuple[PNet, RNet, ONet] | None = None,
                 config: DetectorConfig | None = None) -> None:
        self.pnet, self.rnet, self.onet = nets if nets is not None else load_mtcnn_nets()
        self.config = config if config is not None else DetectorConfig()

    # -- public --------------------------------------------------------------------------------

    def detect(self, image_rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Faces of ``image_rgb`` ((H, W, 3) uint8 RGB).

        Returns boxes (N, 4) float32 x1, y1, x2, y2; probs (N,) float32; landmarks (N, 5, 2)
        float32 (x, y); largest box first.
        """
        det = self._detections(self.trace(image_rgb))
        return det.boxes, det.probs, det.landmarks

    @staticmethod
    def _detections(trace: CascadeTrace) -> Detections:
        if trace.detections is None:  # _run always fills it; guard against a partial trace
            raise RuntimeError("cascade trace has no detections")
        return trace.detections

    def trace(self, image_rgb: np.ndarray) -> CascadeTrace:
        """Run the cascade and keep every stage's inputs and boxes (for parity tests, calibration)."""
        img = self._to_tensor(image_rgb)
        with torch.no_grad():
            return self._run(img)

    def scales(self, height: int, width: int) -> list[float]:
        """The image pyramid's scales (facenet: 12 / min_face_size, times factor while >= 12 px)."""
        cfg = self.config
        m = float(cfg.pnet_cell_size) / cfg.min_face_size
        side = min(height, width) * m
        scale, out = m, []
        while side >= cfg.pnet_cell_size:
            out.append(scale)
            scale *= cfg.scale_factor
            side *= cfg.scale_factor
        return out

    # -- stages --------------------------------------------------------------------------------

    @staticmethod
    def _to_tensor(image_rgb: np.ndarray) -> torch.Tensor:
        if not isinstance(image_rgb, np.ndarray) or image_rgb.dtype != np.uint8 \
                or image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
            raise ImageFormatError(
                f"expected an (H, W, 3) uint8 RGB array, got {getattr(image_rgb, 'shape', None)} "
                f"{getattr(image_rgb, 'dtype', type(image_rgb).__name__)}")
        return torch.from_numpy(np.ascontiguousarray(image_rgb)).permute(2, 0, 1)[None].float()

    def _normalise(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.config.pixel_offset) * self.config.pixel_scale

    def _run(self, img: torch.Tensor) -> CascadeTrace:
        cfg = self.config
        height, width = int(img.shape[2]), int(img.shape[3])
        tr = CascadeTrace()
        tr.scales = self.scales(height, width)

        # Stage 1: P-Net over the pyramid.
        per_scale = []
        for scale in tr.scales:
            size = (int(height * scale + 1), int(width * scale + 1))
            level = self._normalise(F.interpolate(img, size=size, mode="area"))
            tr.pyramid.append(level)
            reg, prob = self.pnet(level)
            cand = self._candidates(reg[0], prob[0, 1], scale, cfg.thresholds[0])
            keep = nms(cand[:, :4], cand[:, 4], cfg.nms_pnet_scale)
            per_scale.append(cand[keep])
        cand = torch.cat(per_scale) if per_scale else torch.zeros(0, 9)
        cand = cand[nms(cand[:, :4], cand[:, 4], cfg.nms_pnet_all)]
        w = cand[:, 2] - cand[:, 0]
        h = cand[:, 3] - cand[:, 1]
        boxes = torch.stack([cand[:, 0] + cand[:, 5] * w, cand[:, 1] + cand[:, 6] * h,
                             cand[:, 2] + cand[:, 7] * w, cand[:, 3] + cand[:, 8] * h, cand[:, 4]], 1)
        boxes = square(boxes)
        tr.stage1_boxes = boxes

        # Stage 2: R-Net on 24x24 crops.
        if len(boxes):
            boxes, crops = self._crops(img, boxes, RNET_SIZE)
            tr.rnet_crops = crops
            if len(boxes):
                reg, prob = self.rnet(crops)
                score = prob[:, 1]
                ok = score > cfg.thresholds[1]
                boxes = torch.cat([boxes[ok, :4], score[ok, None]], 1)
                reg = reg[ok]
                keep = nms(boxes[:, :4], boxes[:, 4], cfg.nms_rnet)
                boxes = square(regress(boxes[keep], reg[keep]))
        tr.stage2_boxes = boxes

        # Stage 3: O-Net on 48x48 crops, landmarks, "Min" NMS.
        points = torch.zeros(0, 5, 2)
        if len(boxes):
            boxes, crops = self._crops(img, boxes, ONET_SIZE)
            tr.onet_crops = crops
            if len(boxes):
                reg, marks, prob = self.onet(crops)
                score = prob[:, 1]
                ok = score > cfg.thresholds[2]
                boxes = torch.cat([boxes[ok, :4], score[ok, None]], 1)
                reg, marks = reg[ok], marks[ok]
                bw = (boxes[:, 2] - boxes[:, 0] + 1)[:, None]
                bh = (boxes[:, 3] - boxes[:, 1] + 1)[:, None]
                px = bw * marks[:, :5] + boxes[:, 0:1] - 1
                py = bh * marks[:, 5:] + boxes[:, 1:2] - 1
                points = torch.stack([px, py], 2)
                boxes = regress(boxes, reg)
                keep = nms(boxes[:, :4], boxes[:, 4], cfg.nms_onet, mode="min")
                boxes, points = boxes[keep], points[keep]

        boxes_np = boxes[:, :4].numpy().astype(np.float32).reshape(-1, 4)
        probs_np = boxes[:, 4].numpy().astype(np.float32).reshape(-1)
        points_np = points.numpy().astype(np.float32).reshape(-1, 5, 2)
        area = (boxes_np[:, 2] - boxes_np[:, 0]) * (boxes_np[:, 3] - boxes_np[:, 1])
        order = np.argsort(-area, kind="stable")
        tr.detections = Detections(boxes_np[order], probs_np[order], points_np[order])
        return tr

    def _candidates(self, reg: torch.Tensor, prob: torch.Tensor, scale: float,
                    threshold: float) -> torch.Tensor:
        """P-Net cells with prob >= threshold -> rows x1, y1, x2, y2, score, reg(4) in image pixels.

        reg (4, h, w), prob (h, w). A cell at (row, col) covers a 12-pixel window at stride 2 of
        the scaled image; coordinates are floored after dividing by the scale, as in facenet.
        """
        cfg = self.config
        mask = prob >= threshold
        idx = mask.nonzero()  # (K, 2) row, col, row-major order
        score = prob[mask]
        offsets = reg[:, mask].T
        xy = idx.flip(1).to(reg.dtype)
        top_left = torch.floor((cfg.pnet_stride * xy + 1) / scale)
        bottom_right = torch.floor((cfg.pnet_stride * xy + cfg.pnet_cell_size) / scale)
        return torch.cat([top_left, bottom_right, score[:, None], offsets], 1)

    def _crops(self, img: torch.Tensor, boxes: torch.Tensor, size: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Crop each box (clipped to the image) and area-resize to size x size, normalised.

        Boxes whose clipped window is empty are dropped (facenet would misalign them).
        """
        height, width = int(img.shape[2]), int(img.shape[3])
        win = crop_windows(boxes, width, height)
        ok = (win[:, 2] > win[:, 0]) & (win[:, 3] > win[:, 1])
        crops = [F.interpolate(img[:, :, y0:y1, x0:x1], size=(size, size), mode="area")
                 for x0, y0, x1, y1 in win[ok]]
        if not crops:
            return boxes[:0], torch.zeros(0, 3, size, size)
        return boxes[torch.from_numpy(ok)], self._normalise(torch.cat(crops))
