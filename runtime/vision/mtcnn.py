"""MTCNN face detection in numpy/OpenCV over the bundle's three ONNX graphs (P-, R-, O-Net).

The cascade reproduces facenet-pytorch's ``MTCNN.detect`` with its default settings; every
constant comes from the manifest's :class:`~ugotme.runtime.bundle.manifest.DetectorConfig`:

1. Image pyramid: scales m * f**k with m = cell / min_face_size while the shorter side times the
   scale stays >= cell; each level is int(h * s + 1) x int(w * s + 1).
2. P-Net on every level -> cells with p >= thresholds[0] -> boxes; NMS (IoU 0.5) per level, then
   NMS (IoU 0.7) over all levels; regression (widths without +1); squared.
3. 24x24 crops of the clipped boxes -> R-Net -> p > thresholds[1]; NMS 0.7; regression (+1); squared.
4. 48x48 crops -> O-Net -> p > thresholds[2]; landmarks from the boxes before regression;
   regression; final NMS with intersection-over-minimum 0.7.
Faces are returned largest box first (facenet's default ``select_largest=True`` order).

Resizing: facenet resizes with ``interpolate(mode="area")`` (adaptive average pooling over
whole-pixel windows). Both the pyramid levels and the 24x24 / 48x48 crops are computed exactly
that way here, from one integral image per frame with index arithmetic (``boxes.py``), for all
candidates at once (no Python loop over candidates). Measured on the astronaut photo and five
composed scenes (15 faces): same faces, boxes and landmarks equal to facenet-pytorch's to float
rounding (< 0.05 px), same scores. ``pyramid_resize="cv2_area"`` uses ``cv2.resize(INTER_AREA)``
for the pyramid instead (fractional-pixel weights): same faces, but boxes move by up to ~5 px
and it was not faster here, so it is only an option.

Downscaled detection (``DetectorOptions.detect_max_side``): the frame is first shrunk with
INTER_AREA so that its longer side is at most ``detect_max_side``, the cascade runs on that, and
boxes and landmarks are mapped back to full-frame pixels (face crops are then taken from the full
frame, so the face encoder still sees full-resolution pixels). Trade-off: cost falls with the
pixel count, but the smallest face found grows by the same factor: min_face_size (20 px) on a
640-wide copy of a 1280x720 frame is 40 px in the full frame, which is also the active-speaker
size threshold (FacePreprocess.min_size), so 640 loses no usable speaker face on a 720p camera.
Boxes get coarser: up to ~7 px (landmarks ~2.5 px) from the full-resolution boxes at 640.
Measured (1 intra-op thread, median CPU time per 1280x720 frame, 3 faces): full 200 ms, 640
75 ms, 480 64 ms, 320 37 ms; a 640x480 frame at full resolution 68 ms. ONNX Runtime takes about
two thirds of it; pooling, crops and NMS the rest.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np
import onnxruntime as ort

from ugotme.runtime.vision import boxes as bx
from ugotme.runtime.bundle.loader import Bundle
from ugotme.runtime.errors import ManifestError
from ugotme.runtime.vision.yield_point import NO_YIELD, YieldPoint
from ugotme.runtime.frames.decode import BGR, CHANNEL_ORDERS, RGB
from ugotme.runtime.bundle.manifest import ROLE_ONET, ROLE_PNET, ROLE_RNET, DetectorConfig, graph_signature
from ugotme.runtime.results import FaceBox

log = logging.getLogger(__name__)

PYRAMID_RESIZES: tuple[str, ...] = ("cv2_area", "exact_area")
REGION_MAX_SIDE = 320  # detect_region works on the region shrunk to at most this side


@dataclass(frozen=True)
class DetectorOptions:
    """Runtime choices of the detector (the cascade's constants are in DetectorConfig).

    detect_max_side: run the cascade on a copy shrunk so its longer side is at most this many
      pixels (None: full resolution). See the module docstring for the trade-off.
    pyramid_resize: "exact_area" (facenet's adaptive pooling: identical boxes) or "cv2_area"
      (cv2.resize INTER_AREA: boxes differ from facenet's by up to a few px).
    """

    detect_max_side: Optional[int] = None
    pyramid_resize: str = "exact_area"

    def __post_init__(self) -> None:
        if self.detect_max_side is not None and (
                isinstance(self.detect_max_side, bool) or not isinstance(self.detect_max_side, int)
                or self.detect_max_side < 12):
            raise ValueError(f"detect_max_side must be an int >= 12 or None, got {self.detect_max_side!r}")
        if self.pyramid_resize not in PYRAMID_RESIZES:
            raise ValueError(f"pyramid_resize {self.pyramid_resize!r} not in {PYRAMID_RESIZES}")


def pyramid_scales(height: int, width: int, config: DetectorConfig,
                   min_face_size: Optional[float] = None) -> list[float]:
    """The pyramid scales for an image of this size (facenet's loop, in float64); min_face_size
    overrides the config's (smallest face in ``image`` pixels)."""
    cell = float(config.pnet_cell_size)
    m = cell / (min_face_size if min_face_size is not None else config.min_face_size)
    minl = min(height, width) * m
    scales = []
    scale = m
    while minl >= cell:
        scales.append(scale)
        scale *= config.scale_factor
        minl *= config.scale_factor
    return scales


class _Graph:
    """One ONNX session with the manifest's input/output names for its role."""

    def __init__(self, role: str, session: ort.InferenceSession) -> None:
        sig = graph_signature(role)
        self.role = role
        self.session = session
        self.input = sig.inputs[0].name
        self.outputs = [t.name for t in sig.outputs]
        names = [i.name for i in session.get_inputs()]
        if names != [self.input]:
            raise ManifestError(f"graph {role}: inputs {names} != manifest [{self.input!r}]")
        self.crop = sig.inputs[0].shape[-1]  # 24 / 48 for R/O-Net (symbolic for P-Net)

    def run(self, x: np.ndarray) -> list[np.ndarray]:
        return self.session.run(self.outputs, {self.input: x})


class FaceDetector:
    """MTCNN over ONNX sessions. Not thread-safe (reuses buffers): one detector per thread."""

    def __init__(self, pnet: ort.InferenceSession, rnet: ort.InferenceSession,
                 onet: ort.InferenceSession, config: DetectorConfig,
                 options: DetectorOptions = DetectorOptions(), yield_point: YieldPoint = NO_YIELD) -> None:
        if config.channel_order not in CHANNEL_ORDERS:
            raise ManifestError(f"detector channel_order {config.channel_order!r} not in {CHANNEL_ORDERS}")
        self.config = config
        self.options = options
        self._pnet = _Graph(ROLE_PNET, pnet)
        self._rnet = _Graph(ROLE_RNET, rnet)
        self._onet = _Graph(ROLE_ONET, onet)
        self._level_buffer = np.empty(0, np.float32)  # reused P-Net input storage
        self._integral = np.empty((0, 0, 3), np.int32)  # reused summed-area table
        self._plans: dict[tuple[int, int], list[tuple[float, int, int]]] = {}
        self._yield = yield_point  # between cascade stages: the vision worker may park there for a turn

    @classmethod
    def from_bundle(cls, bundle: Bundle, options: DetectorOptions = DetectorOptions(),
                    yield_point: YieldPoint = NO_YIELD) -> "FaceDetector":
        """Build from an opened bundle (open_bundle, or open_graphs with the three MTCNN roles)."""
        sessions = bundle.sessions
        missing = [r for r in (ROLE_PNET, ROLE_RNET, ROLE_ONET) if r not in sessions]
        if missing:
            raise ManifestError(f"bundle has no session for {missing}")
        return cls(sessions[ROLE_PNET], sessions[ROLE_RNET], sessions[ROLE_ONET],
                   bundle.manifest.detector, options, yield_point)

    # --- public -------------------------------------------------------------------------------

    def detect(self, image: np.ndarray, channel_order: str = BGR) -> list[FaceBox]:
        """Detect faces.

        image: (H, W, 3) uint8 in ``channel_order`` ("BGR" or "RGB"); views (e.g. over a raw
          frame buffer, or with negative strides) are fine and are not copied.
        Returns FaceBoxes in full-frame pixel coordinates (float x1, y1, x2, y2 as facenet:
          boxes may extend past the image border), score = O-Net probability, 5 landmarks
          (left eye, right eye, nose, left and right mouth corner) as (x, y); largest box first.
          An image without faces gives [].
        """
        _check_image(image, channel_order)
        full_h, full_w = image.shape[:2]
        work, sx, sy = self._downscale(image)
        boxes, points = self._cascade(work, channel_order)
        if len(boxes) == 0:
            return []
        if sx != 1.0 or sy != 1.0:
            boxes[:, [0, 2]] *= sx
            boxes[:, [1, 3]] *= sy
            points[:, :, 0] *= sx
            points[:, :, 1] *= sy
        log.debug("%dx%d: %d faces", full_w, full_h, len(boxes))
        return _face_boxes(boxes, points)

    def detect_region(self, image: np.ndarray, region: tuple[float, float, float, float],
                      min_face_size: float, channel_order: str = BGR) -> list[FaceBox]:
        """Detect faces of at least ``min_face_size`` px inside ``region`` (x1, y1, x2, y2 in
        ``image`` pixels, clipped to the image), in full-image coordinates, largest first.

        The focus mode of the streaming worker (``vision.py``): around a tracked speaker's box
        with a minimum of most of its size, the pyramid starts small (a region three faces wide
        gives a first level of about 72 px), so P-Net costs a fraction of a full frame's and
        R-Net sees a handful of candidates. The region is shrunk with INTER_AREA to at most
        ``REGION_MAX_SIDE`` first (a near face need not be searched at full resolution).
        """
        _check_image(image)
        if not (math.isfinite(min_face_size) and min_face_size > 0):
            raise ValueError(f"min_face_size must be a positive number, got {min_face_size!r}")
        h, w = image.shape[:2]
        x1, y1 = max(0, int(math.floor(region[0]))), max(0, int(math.floor(region[1])))
        x2, y2 = min(w, int(math.ceil(region[2]))), min(h, int(math.ceil(region[3])))
        if x2 - x1 < self.config.pnet_cell_size or y2 - y1 < self.config.pnet_cell_size:
            return []
        sub = image[y1:y2, x1:x2]
        s = min(1.0, REGION_MAX_SIDE / max(x2 - x1, y2 - y1))
        if s < 1.0:
            sw, sh = max(1, round((x2 - x1) * s)), max(1, round((y2 - y1) * s))
            sub = cv2.resize(np.ascontiguousarray(sub), (sw, sh), interpolation=cv2.INTER_AREA)
            sx, sy = (x2 - x1) / sw, (y2 - y1) / sh
        else:
            sx = sy = 1.0
        min_work = max(float(self.config.pnet_cell_size), min_face_size / sx)
        boxes, points = self._cascade(sub, channel_order, min_face_size=min_work)
        if len(boxes) == 0:
            return []
        boxes[:, [0, 2]] = boxes[:, [0, 2]] * sx + x1
        boxes[:, [1, 3]] = boxes[:, [1, 3]] * sy + y1
        points[:, :, 0] = points[:, :, 0] * sx + x1
        points[:, :, 1] = points[:, :, 1] * sy + y1
        return _face_boxes(boxes, points)

    def refine(self, image: np.ndarray, box: tuple[float, float, float, float],
               channel_order: str = BGR) -> Optional[FaceBox]:
        """O-Net alone on ``box`` (the speaker's box in the previous frame): the face there now, or
        None when O-Net's probability does not pass its threshold (or the box lies outside).

        The focus mode's cheap step: the cascade's last stage applied to the squared box, as the
        cascade applies it to R-Net's boxes, with the crop cut from the full-resolution image;
        P-Net, R-Net and their pyramid are skipped. Full-frame coordinates, like ``detect``.
        """
        _check_image(image, channel_order)
        if not all(math.isfinite(v) for v in box) or box[2] <= box[0] or box[3] <= box[1]:
            raise ValueError(f"box must be finite (x1, y1, x2, y2) with x2 > x1 and y2 > y1, got {box!r}")
        h, w = image.shape[:2]
        squared = bx.square(np.array([box], np.float32))
        windows, valid = bx.crop_windows(squared, w, h)
        if not valid[0]:
            return None
        r0, r1, c0, c1 = (int(v) for v in windows[0])
        # the summed-area table of the crop's window only; boxes shifted into its coordinates by
        # whole pixels, so the crop window is the one the full image would give
        shift = np.array([c0, r0, c0, r0], np.float32)
        integral = self._integral_of(image[r0:r1, c0:c1])
        boxes, crops = self._crops(integral, squared - shift, c1 - c0, r1 - r0, self._onet.crop,
                                   self._channels(channel_order))
        if len(boxes) == 0:
            return None
        reg, marks, prob = self._onet.run(crops)
        if not prob[0, 1] > self.config.thresholds[2]:
            return None
        boxes = np.concatenate([boxes[:, :4] + shift, prob[:, 1:2]], axis=1)
        points = self._landmarks(boxes, marks)
        return _face_boxes(bx.regress(boxes, reg, plus_one=True), points)[0]

    # --- stages -------------------------------------------------------------------------------

    def _downscale(self, image: np.ndarray) -> tuple[np.ndarray, float, float]:
        h, w = image.shape[:2]
        limit = self.options.detect_max_side
        if limit is None or max(h, w) <= limit:
            return image, 1.0, 1.0
        s = limit / max(h, w)
        sw, sh = max(1, round(w * s)), max(1, round(h * s))
        small = cv2.resize(np.ascontiguousarray(image), (sw, sh), interpolation=cv2.INTER_AREA)
        return small, w / sw, h / sh

    def _plan(self, h: int, w: int, min_face_size: Optional[float] = None) -> list[tuple[float, int, int]]:
        """(scale, level height, level width) per pyramid level, cached per frame size (region
        plans, whose sizes vary frame to frame, are not cached)."""
        plan = self._plans.get((h, w)) if min_face_size is None else None
        if plan is None:
            plan = [(s, int(h * s + 1), int(w * s + 1))
                    for s in pyramid_scales(h, w, self.config, min_face_size)]
            if min_face_size is None:
                self._plans[(h, w)] = plan
            need = max((3 * lh * lw for _, lh, lw in plan), default=0)
            if need > self._level_buffer.size:
                self._level_buffer = np.empty(need, np.float32)
        return plan

    def _channels(self, channel_order: str) -> slice:
        """Slice of the last (channel) axis giving the nets' order: a view, never a copy."""
        return slice(None) if channel_order == self.config.channel_order else slice(None, None, -1)

    def _normalise(self, pixels: np.ndarray, out: np.ndarray) -> np.ndarray:
        """(x - offset) * scale in place into ``out`` (float32)."""
        np.subtract(pixels, np.float32(self.config.pixel_offset), out=out, dtype=np.float32)
        np.multiply(out, np.float32(self.config.pixel_scale), out=out)
        return out

    def _cascade(self, image: np.ndarray, channel_order: str,
                 min_face_size: Optional[float] = None) -> tuple[np.ndarray, np.ndarray]:
        """Boxes (N, 5) float32 (x1, y1, x2, y2, score) and landmarks (N, 5, 2) in ``image`` pixels."""
        cfg = self.config
        h, w = image.shape[:2]
        ch = self._channels(channel_order)
        empty = (np.empty((0, 5), np.float32), np.empty((0, 5, 2), np.float32))
        plan = self._plan(h, w, min_face_size)
        if not plan:
            return empty
        integral: Optional[np.ndarray] = None
        if self.options.pyramid_resize == "exact_area":
            integral = self._integral_of(image)

        # Stage 1: P-Net over the pyramid.
        per_level = []
        for scale, lh, lw in plan:
            self._yield.pause_here(in_encode=False)
            x = self._level_buffer[:3 * lh * lw].reshape(1, 3, lh, lw)
            if integral is not None:
                level = bx.area_resize_image(integral, lh, lw)
            else:
                level = cv2.resize(image, (lw, lh), interpolation=cv2.INTER_AREA)
            self._normalise(level[:, :, ch].transpose(2, 0, 1)[None], x)
            reg, prob = self._pnet.run(x)
            cand = bx.candidates_from_pnet(prob[0, 1], reg[0], scale, cfg.thresholds[0],
                                           cfg.pnet_stride, cfg.pnet_cell_size)
            if len(cand):
                per_level.append(cand[bx.nms(cand, cand[:, 4], cfg.nms_pnet_scale)])
        if not per_level:
            return empty
        cand = np.concatenate(per_level)
        cand = cand[bx.nms(cand, cand[:, 4], cfg.nms_pnet_all)]
        boxes = bx.square(bx.regress(cand[:, :5], cand[:, 5:9], plus_one=False))

        if integral is None:
            integral = self._integral_of(image)

        # Stage 2: R-Net on 24x24 crops.
        self._yield.pause_here(in_encode=False)
        boxes, crops = self._crops(integral, boxes, w, h, self._rnet.crop, ch)
        if len(boxes) == 0:
            return empty
        reg, prob = self._rnet.run(crops)
        keep = prob[:, 1] > cfg.thresholds[1]
        boxes = np.concatenate([boxes[keep, :4], prob[keep, 1:2]], axis=1)
        reg = reg[keep]
        pick = bx.nms(boxes, boxes[:, 4], cfg.nms_rnet)
        boxes = bx.square(bx.regress(boxes[pick], reg[pick], plus_one=True))
        if len(boxes) == 0:
            return empty

        # Stage 3: O-Net on 48x48 crops, landmarks, final NMS.
        self._yield.pause_here(in_encode=False)
        boxes, crops = self._crops(integral, boxes, w, h, self._onet.crop, ch)
        if len(boxes) == 0:
            return empty
        reg, marks, prob = self._onet.run(crops)
        keep = prob[:, 1] > cfg.thresholds[2]
        boxes = np.concatenate([boxes[keep, :4], prob[keep, 1:2]], axis=1)
        reg, marks = reg[keep], marks[keep]
        points = self._landmarks(boxes, marks)
        boxes = bx.regress(boxes, reg, plus_one=True)
        pick = bx.nms(boxes, boxes[:, 4], cfg.nms_onet, mode=bx.NMS_MIN)
        return boxes[pick], points[pick]

    @staticmethod
    def _landmarks(boxes: np.ndarray, marks: np.ndarray) -> np.ndarray:
        """(N, 5, 2) float32 landmark pixels from O-Net's (N, 10) box-relative output (facenet's)."""
        bw = boxes[:, 2:3] - boxes[:, 0:1] + np.float32(1)
        bh = boxes[:, 3:4] - boxes[:, 1:2] + np.float32(1)
        return np.stack([bw * marks[:, :5] + boxes[:, 0:1] - np.float32(1),
                         bh * marks[:, 5:] + boxes[:, 1:2] - np.float32(1)], axis=2).astype(np.float32)

    def _integral_of(self, image: np.ndarray) -> np.ndarray:
        h, w = image.shape[:2]
        n = (h + 1) * (w + 1) * 3
        if self._integral.shape != (h + 1, w + 1, 3):
            if n > self._integral.size:
                self._integral = np.empty((h + 1, w + 1, 3), np.int32)
            else:  # a smaller region: a view of the frame-sized buffer (no allocation per frame)
                view = self._integral.reshape(-1)[:n].reshape(h + 1, w + 1, 3)
                return bx.integral_image(np.ascontiguousarray(image), out=view)
        return bx.integral_image(np.ascontiguousarray(image), out=self._integral)

    def _crops(self, integral: np.ndarray, boxes: np.ndarray, w: int, h: int, size: int,
               ch: slice) -> tuple[np.ndarray, np.ndarray]:
        """Boxes with a non-empty clipped window and their (N, 3, size, size) normalised crops."""
        windows, valid = bx.crop_windows(boxes, w, h)
        if not valid.all():
            # facenet skips such crops too (its arrays would no longer line up); drop the boxes
            boxes, windows = boxes[valid], windows[valid]
        if len(boxes) == 0:
            return boxes, np.empty((0, 3, size, size), np.float32)
        crops = bx.area_resize_windows(integral, windows, size, size)  # (N, size, size, 3)
        out = np.empty((len(boxes), 3, size, size), np.float32)
        return boxes, self._normalise(crops[:, :, :, ch].transpose(0, 3, 1, 2), out)


def _check_image(image: object, channel_order: Optional[str] = None) -> None:
    """ValueError unless ``image`` is (H, W, 3) uint8 and ``channel_order`` (when given) is known."""
    if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8, got {type(image).__name__} {getattr(image, 'shape', None)}")
    if channel_order is not None and channel_order not in CHANNEL_ORDERS:
        raise ValueError(f"channel_order {channel_order!r} not in {CHANNEL_ORDERS}")




def _face_boxes(boxes: np.ndarray, points: np.ndarray) -> list[FaceBox]:
    """FaceBoxes, largest box first (facenet's select_largest order)."""
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    order = np.argsort(-area, kind="stable")
    return [FaceBox(box=tuple(float(v) for v in boxes[i, :4]), score=float(boxes[i, 4]),
                    landmarks=tuple((float(x), float(y)) for x, y in points[i]))
            for i in order]


__all__ = ["FaceDetector", "DetectorOptions", "pyramid_scales", "PYRAMID_RESIZES", "RGB", "BGR"]

