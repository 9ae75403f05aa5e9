"""Box arithmetic of the MTCNN cascade, vectorised in numpy.

Boxes are float32 arrays of shape (N, >=4) whose first columns are x1, y1, x2, y2 in pixels of
the detection image (column 4 is the score where present). The conventions (which operations
add 1 to widths, how overlaps are counted) follow facenet-pytorch's ``detect_face`` so that the
cascade reproduces its boxes; each function says which convention it uses.

Also here: an exact "area" resize (torch ``interpolate(mode="area")`` = adaptive average
pooling) of many boxes at once, computed from one integral image with index arithmetic, so the
24x24 / 48x48 crops of hundreds of candidates need no Python loop.
"""

from __future__ import annotations

import logging
from typing import Optional

import cv2
import numpy as np

log = logging.getLogger(__name__)

NMS_UNION = "union"  # IoU without +1 (torchvision.ops.nms, used by facenet's first two stages)
NMS_MIN = "min"  # intersection over the smaller area, areas with +1 (facenet's final stage)


def nms(boxes: np.ndarray, scores: np.ndarray, threshold: float, mode: str = NMS_UNION) -> np.ndarray:
    """Greedy non-maximum suppression.

    boxes (N, >=4) float, scores (N,) float. Returns int64 indices of kept boxes in descending
    score order. A box is suppressed when its overlap with a kept, higher-scoring box is
    > threshold. ``mode``: NMS_UNION (IoU, areas (x2-x1)*(y2-y1) as torchvision) or NMS_MIN
    (intersection / min area, areas and intersections with +1 as facenet's numpy NMS).
    The loop runs once per *kept* box; each pass compares it with all remaining boxes at once.
    """
    n = len(boxes)
    if n == 0:
        return np.empty(0, np.int64)
    if mode not in (NMS_UNION, NMS_MIN):
        raise ValueError(f"nms mode {mode!r} not in ({NMS_UNION!r}, {NMS_MIN!r})")
    one = 1.0 if mode == NMS_MIN else 0.0
    order = np.argsort(-np.asarray(scores, np.float64), kind="stable")
    # coordinates in score order, so each pass works on contiguous slices of the survivors
    x1, y1, x2, y2 = (boxes[order, k].astype(np.float64) for k in range(4))
    area = (x2 - x1 + one) * (y2 - y1 + one)
    keep = np.empty(n, np.int64)
    count = 0
    alive = np.arange(n)
    while alive.size:
        i = alive[0]
        keep[count] = order[i]
        count += 1
        rest = alive[1:]
        w = np.minimum(x2[i], x2[rest]) - np.maximum(x1[i], x1[rest]) + one
        h = np.minimum(y2[i], y2[rest]) - np.maximum(y1[i], y1[rest]) + one
        inter = np.maximum(w, 0.0) * np.maximum(h, 0.0)
        if mode == NMS_MIN:
            denom = np.minimum(area[i], area[rest])
        else:
            denom = area[i] + area[rest] - inter
        # zero-area boxes: inter is 0 too, so the overlap is 0 (no division by zero)
        alive = rest[inter <= threshold * np.maximum(denom, 1e-12)]
    return keep[:count]


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU (no +1) between every box of a (N, >=4) and b (M, >=4) -> (N, M) float64."""
    a = np.atleast_2d(np.asarray(a, np.float64))[:, :4]
    b = np.atleast_2d(np.asarray(b, np.float64))[:, :4]
    w = np.clip(np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0]), 0, None)
    h = np.clip(np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1]), 0, None)
    inter = w * h
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(union > 0, inter / union, 0.0)


def candidates_from_pnet(prob: np.ndarray, reg: np.ndarray, scale: float, threshold: float,
                         stride: int, cell_size: int) -> np.ndarray:
    """P-Net output map -> candidate boxes in detection-image pixels.

    prob (h, w) face probability; reg (4, h, w). Cells with prob >= threshold become boxes
    floor((stride * cell + 1) / scale) .. floor((stride * cell + cell_size) / scale) (float32
    arithmetic, as facenet). Returns (N, 9) float32: x1, y1, x2, y2, score, reg x1, y1, x2, y2
    in row-major cell order.
    """
    rows, cols = np.nonzero(prob >= threshold)
    out = np.empty((rows.size, 9), np.float32)
    if rows.size == 0:
        return out
    s = np.float32(scale)
    xy = np.stack([cols, rows], axis=1).astype(np.float32)
    out[:, 0:2] = np.floor((np.float32(stride) * xy + np.float32(1)) / s)
    out[:, 2:4] = np.floor((np.float32(stride) * xy + np.float32(cell_size)) / s)
    out[:, 4] = prob[rows, cols]
    out[:, 5:9] = reg[:, rows, cols].T
    return out


def regress(boxes: np.ndarray, reg: np.ndarray, plus_one: bool) -> np.ndarray:
    """Apply box regression: x1 += r0 * w, y1 += r1 * h, x2 += r2 * w, y2 += r3 * h.

    w = x2 - x1 (+ 1 when ``plus_one``: facenet's ``bbreg`` after R-Net and O-Net; the
    post-P-Net step uses no +1). boxes (N, >=4), reg (N, 4). Returns a new float32 array with
    the same columns (score kept).
    """
    out = np.array(boxes, np.float32, copy=True)
    one = np.float32(1.0 if plus_one else 0.0)
    w = out[:, 2] - out[:, 0] + one
    h = out[:, 3] - out[:, 1] + one
    reg = np.asarray(reg, np.float32)
    out[:, 0] += reg[:, 0] * w
    out[:, 1] += reg[:, 1] * h
    out[:, 2] += reg[:, 2] * w
    out[:, 3] += reg[:, 3] * h
    return out


def square(boxes: np.ndarray) -> np.ndarray:
    """Grow each box to a square of side max(w, h) around its centre (facenet's ``rerec``).
    Returns a new float32 array (other columns kept)."""
    out = np.array(boxes, np.float32, copy=True)
    w = out[:, 2] - out[:, 0]
    h = out[:, 3] - out[:, 1]
    side = np.maximum(w, h)
    out[:, 0] += w * np.float32(0.5) - side * np.float32(0.5)
    out[:, 1] += h * np.float32(0.5) - side * np.float32(0.5)
    out[:, 2] = out[:, 0] + side
    out[:, 3] = out[:, 1] + side
    return out


def crop_windows(boxes: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Integer crop windows of boxes clipped to the image, as facenet's ``pad`` + slicing.

    Coordinates are truncated toward zero; the window is rows [y1 - 1, y2) and columns
    [x1 - 1, x2) with x1, y1 raised to >= 1 and x2, y2 lowered to <= width, height.
    Returns (windows (N, 4) int64 as r0, r1, c0, c1; valid (N,) bool: non-empty windows).
    """
    b = np.trunc(np.asarray(boxes[:, :4], np.float64)).astype(np.int64)
    c0 = np.maximum(b[:, 0], 1) - 1
    r0 = np.maximum(b[:, 1], 1) - 1
    c1 = np.minimum(b[:, 2], width)
    r1 = np.minimum(b[:, 3], height)
    windows = np.stack([r0, r1, c0, c1], axis=1)
    return windows, (r1 > r0) & (c1 > c0)


def integral_image(image: np.ndarray, out: Optional[np.ndarray] = None) -> np.ndarray:
    """(H, W, C) uint8 -> (H + 1, W + 1, C) int32 summed-area table (exact integer sums).

    ``out``: an (H + 1, W + 1, C) int32 array to write into (reused across frames)."""
    shape = (image.shape[0] + 1, image.shape[1] + 1, image.shape[2])
    if out is not None and (out.shape != shape or out.dtype != np.int32):
        raise ValueError(f"integral buffer must be {shape} int32, got {out.shape} {out.dtype}")
    result = cv2.integral(image, out, cv2.CV_32S) if out is not None else cv2.integral(image, sdepth=cv2.CV_32S)
    return result.reshape(shape)


def _pool_bounds(start: np.ndarray, length: np.ndarray, out: int) -> tuple[np.ndarray, np.ndarray]:
    """Adaptive-pooling window bounds (as torch): floor(i*L/out) .. ceil((i+1)*L/out), offset."""
    i = np.arange(out, dtype=np.int64)
    lo = start[:, None] + (i[None, :] * length[:, None]) // out
    hi = start[:, None] + ((i[None, :] + 1) * length[:, None] + out - 1) // out
    return lo, hi


def area_resize_image(integral: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """Exact adaptive-average-pool resize of a whole image (torch ``mode="area"``).

    integral: (H + 1, W + 1, C) int32 from integral_image. Returns (out_h, out_w, C) float32
    pixel means in 0..255, channels as in the source. Separable: whole rows of the integral image
    are gathered first, then columns, so the cost is about two passes over the output.
    """
    h, w = integral.shape[0] - 1, integral.shape[1] - 1
    zero = np.zeros(1, np.int64)
    ylo, yhi = (a[0] for a in _pool_bounds(zero, np.array([h]), out_h))
    xlo, xhi = (a[0] for a in _pool_bounds(zero, np.array([w]), out_w))
    rows = integral[yhi] - integral[ylo]  # (out_h, W + 1, C) column-cumulative sums of the bands
    sums = np.take(rows, xhi, axis=1) - np.take(rows, xlo, axis=1)
    count = ((yhi - ylo)[:, None] * (xhi - xlo)[None, :]).astype(np.float32)
    # int32 sums cast to float32 inside the division: the same values as astype then divide, one pass less
    return np.divide(sums, count[:, :, None], dtype=np.float32)


def area_resize_windows(integral: np.ndarray, windows: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """Exact adaptive-average-pool resize of many windows at once (torch ``mode="area"``).

    integral: (H + 1, W + 1, C) int32 from integral_image. windows: (N, 4) int64 r0, r1, c0, c1,
    all non-empty. Returns (N, out_h, out_w, C) float32 pixel means in 0..255, channels as in the
    source. Works for shrinking and enlarging alike (enlarging repeats pixels, as adaptive
    pooling does).
    """
    r0, r1, c0, c1 = (windows[:, k] for k in range(4))
    ylo, yhi = _pool_bounds(r0, r1 - r0, out_h)  # (N, out_h)
    xlo, xhi = _pool_bounds(c0, c1 - c0, out_w)  # (N, out_w)
    count = ((yhi - ylo)[:, :, None] * (xhi - xlo)[:, None, :]).astype(np.float32)
    stride = integral.shape[1]
    flat = integral.reshape(-1, integral.shape[2])
    ylo, yhi = ylo[:, :, None] * stride, yhi[:, :, None] * stride
    xlo, xhi = xlo[:, None, :], xhi[:, None, :]
    # np.take along axis 0 is several times faster than fancy indexing for these row gathers
    sums = np.take(flat, yhi + xhi, axis=0) - np.take(flat, ylo + xhi, axis=0)  # (N, out_h, out_w, C)
    sums -= np.take(flat, yhi + xlo, axis=0)
    sums += np.take(flat, ylo + xlo, axis=0)
    return np.divide(sums, count[:, :, :, None], dtype=np.float32)
