"""A detected face -> a face-encoder input, exactly as the manifest's ``FacePreprocess`` says.

One face: crop the box (plus margin, clipped to the frame) from the FULL frame, resize the crop
to ``crop_size`` x ``crop_size`` with ``interpolation`` (cv2, uint8 result as facenet-pytorch's
``extract_face`` numpy path), put the channels in ``channel_order``, then ``(x - pixel_offset) *
pixel_scale``: a (3, crop_size, crop_size) float32 array in [-1, 1) for the defaults (RGB,
(x - 127.5) / 128, as InceptionResnetV1 was trained).

Margin follows facenet-pytorch's ``extract_face``: ``margin`` is counted in pixels of the
output crop, so the box grows by ``margin * box_side / (crop_size - margin)`` source pixels in
total (half on each side); the window is then truncated to integers and clipped to the frame.
The default margin is 0 (the plain detector box).

``interpolation == "area_down_cubic_up"`` is the paper's training rule: INTER_AREA when the crop
window is taller than ``crop_size``, INTER_CUBIC otherwise.

Neutral normalisation (person-specific, DESIGN.md section 1), against a registered neutral face of
the known person if one is given, otherwise the first face of the utterance's sequence (so that
face's own delta is zero): ``"delta_first_face"``: the encoder sees ``face - neutral`` of the scaled
faces (float32, [-2, 2]); ``"uint8_wrap_delta_first_face"``: it sees ``scaled((x - n) mod 256)`` of
the uint8 crops x and n, the wrapping uint8 subtraction of the paper's training code; ``"none"``
passes faces through.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Optional, Sequence, Union

import cv2
import numpy as np

from ugotme.runtime.errors import ManifestError, UGotMeError
from ugotme.runtime.frames.decode import CHANNEL_ORDERS
from ugotme.runtime.bundle.manifest import NEUTRAL_MODES, FacePreprocess

log = logging.getLogger(__name__)

# cv2 filter per rule; None: "area_down_cubic_up", chosen per crop by its height
INTERPOLATIONS: dict[str, Optional[int]] = {
    "area": cv2.INTER_AREA, "linear": cv2.INTER_LINEAR, "bilinear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC,
    "nearest": cv2.INTER_NEAREST, "lanczos": cv2.INTER_LANCZOS4, "area_down_cubic_up": None}

Box = Sequence[float]


class EmptyCropError(UGotMeError, ValueError):
    """A face box lies outside the frame (its clipped crop window is empty)."""


@dataclass(frozen=True)
class CropWindow:
    """Integer crop window in full-frame pixels: rows y0:y1, columns x0:x1 (non-empty)."""

    x0: int
    y0: int
    x1: int
    y1: int


class FacePreprocessor:
    """Applies one bundle's FacePreprocess. Stateless and thread-safe."""

    def __init__(self, config: FacePreprocess) -> None:
        if config.interpolation not in INTERPOLATIONS:
            raise ManifestError(f"face.interpolation {config.interpolation!r} not in {sorted(INTERPOLATIONS)}")
        if config.channel_order not in CHANNEL_ORDERS:
            raise ManifestError(f"face.channel_order {config.channel_order!r} not in {CHANNEL_ORDERS}")
        if not 0 <= config.margin < config.crop_size:
            raise ManifestError(f"face.margin {config.margin} must be in [0, crop_size)")
        self.config = config
        self.size = int(config.crop_size)
        self._interp = INTERPOLATIONS[config.interpolation]
        self._offset = np.float32(config.pixel_offset)
        self._scale = np.float32(config.pixel_scale)

    @property
    def shape(self) -> tuple[int, int, int]:
        """Shape of one preprocessed face: (3, crop_size, crop_size)."""
        return (3, self.size, self.size)

    def window(self, box: Box, width: int, height: int) -> CropWindow:
        """The crop window of ``box`` (x1, y1, x2, y2 full-frame pixels) in a width x height frame."""
        x1, y1, x2, y2 = (float(v) for v in box[:4])
        m = self.config.margin
        mx = m * (x2 - x1) / (self.size - m)
        my = m * (y2 - y1) / (self.size - m)
        win = CropWindow(int(max(x1 - mx / 2, 0)), int(max(y1 - my / 2, 0)),
                         int(min(x2 + mx / 2, width)), int(min(y2 + my / 2, height)))
        if win.x1 <= win.x0 or win.y1 <= win.y0:
            raise EmptyCropError(f"face box {tuple(round(v, 1) for v in (x1, y1, x2, y2))} has no pixels "
                                 f"inside the {width}x{height} frame")
        return win

    def crop(self, image: np.ndarray, box: Box) -> np.ndarray:
        """The resized crop before scaling: (crop_size, crop_size, 3) uint8 in the image's order."""
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
        win = self.window(box, image.shape[1], image.shape[0])
        region = image[win.y0:win.y1, win.x0:win.x1]
        if region.strides[1] < 0 or region.strides[2] < 0:
            region = np.ascontiguousarray(region)  # cv2 needs positive strides (small copy)
        interp = self._interp
        if interp is None:  # the paper's rule: shrink with INTER_AREA, enlarge with INTER_CUBIC
            interp = cv2.INTER_AREA if region.shape[0] > self.size else cv2.INTER_CUBIC
        return cv2.resize(region, (self.size, self.size), interpolation=interp)

    def preprocess(self, image: np.ndarray, box: Box, channel_order: str = "BGR",
                   out: Optional[np.ndarray] = None) -> np.ndarray:
        """One face.

        image: full frame (H, W, 3) uint8 in ``channel_order`` ("BGR" or "RGB").
        box: x1, y1, x2, y2 in full-frame pixels (a FaceBox.box).
        out: optional (3, crop_size, crop_size) float32 array to write into.
        Returns (3, crop_size, crop_size) float32 in the config's channel order,
        (x - pixel_offset) * pixel_scale ([-1, 1) for the defaults).
        """
        if channel_order not in CHANNEL_ORDERS:
            raise ValueError(f"channel_order {channel_order!r} not in {CHANNEL_ORDERS}")
        if out is None:
            out = np.empty(self.shape, np.float32)
        elif out.shape != self.shape or out.dtype != np.float32:
            raise ValueError(f"out must be {self.shape} float32, got {out.shape} {out.dtype}")
        face = self.crop(image, box)
        if channel_order != self.config.channel_order:
            face = face[:, :, ::-1]
        np.subtract(face.transpose(2, 0, 1), self._offset, out=out, dtype=np.float32)
        np.multiply(out, self._scale, out=out)
        return out

    def preprocess_batch(self, images: Sequence[np.ndarray], boxes: Sequence[Box],
                         channel_orders: Union[str, Sequence[str]] = "BGR",
                         out: Optional[np.ndarray] = None) -> np.ndarray:
        """Several faces (one box per image; the same image may repeat).

        out: optional preallocated (M, 3, crop_size, crop_size) float32 with M >= len(boxes)
        (reused across calls to avoid allocation). Returns the view out[:N] (N = len(boxes)).
        """
        n = len(boxes)
        if len(images) != n:
            raise ValueError(f"{len(images)} images for {n} boxes")
        orders = [channel_orders] * n if isinstance(channel_orders, str) else list(channel_orders)
        if len(orders) != n:
            raise ValueError(f"{len(orders)} channel orders for {n} boxes")
        if out is None:
            out = np.empty((n, *self.shape), np.float32)
        elif out.ndim != 4 or out.shape[1:] != self.shape or out.shape[0] < n or out.dtype != np.float32:
            raise ValueError(f"out must be (>= {n}, {', '.join(map(str, self.shape))}) float32, "
                             f"got {out.shape} {out.dtype}")
        for k in range(n):
            self.preprocess(images[k], boxes[k], orders[k], out=out[k])
        return out[:n]


class NeutralNormaliser:
    """Per-utterance neutral normalisation (see the module docstring). Not thread-safe."""

    def __init__(self, config: FacePreprocess) -> None:
        if config.neutral_normalisation not in NEUTRAL_MODES:
            raise ManifestError(f"face.neutral_normalisation {config.neutral_normalisation!r} not in {NEUTRAL_MODES}")
        self.mode = config.neutral_normalisation
        self.shape = (3, int(config.crop_size), int(config.crop_size))
        self._offset = np.float32(config.pixel_offset)
        self._scale = np.float32(config.pixel_scale)
        self._neutral = np.zeros(self.shape, np.float32)
        self._have_neutral = False
        self.registered = False  # True: the neutral face came from the caller, not the sequence

    @property
    def neutral(self) -> Optional[np.ndarray]:
        """The (3, S, S) float32 neutral face in use, or None before the first face."""
        return self._neutral if self._have_neutral else None

    def reset(self, neutral: Optional[np.ndarray] = None) -> None:
        """Start an utterance. ``neutral``: a registered neutral face of the known person,
        already preprocessed ((3, S, S) float32, as FacePreprocessor.preprocess returns)."""
        if neutral is not None:
            neutral = np.asarray(neutral)
            if neutral.shape != self.shape or neutral.dtype != np.float32:
                raise ValueError(f"neutral face must be {self.shape} float32, got {neutral.shape} {neutral.dtype}")
            self._neutral[...] = neutral
        self._have_neutral = neutral is not None
        self.registered = neutral is not None

    def apply(self, faces: np.ndarray, out: Optional[np.ndarray] = None) -> np.ndarray:
        """Faces of the utterance in sequence order, (N, 3, S, S) float32 preprocessed.

        Returns (N, 3, S, S) float32: the mode's delta (module docstring) or, for "none",
        ``faces`` itself (no copy). The first face ever seen since reset() becomes the neutral face
        when none was registered. ``out`` may be ``faces`` (in place) or a preallocated array.
        """
        if faces.ndim != 4 or faces.shape[1:] != self.shape or faces.dtype != np.float32:
            raise ValueError(f"faces must be (N, {', '.join(map(str, self.shape))}) float32, "
                             f"got {faces.shape} {faces.dtype}")
        if self.mode == "none":
            if out is not None and out is not faces:
                out[...] = faces
                return out
            return faces
        if len(faces) and not self._have_neutral:
            self._neutral[...] = faces[0]
            self._have_neutral = True
        if out is None:
            out = np.empty_like(faces)
        if len(faces):
            np.subtract(faces, self._neutral, out=out)
            if self.mode == "uint8_wrap_delta_first_face":
                self._wrap(out)
        return out

    def _wrap(self, delta: np.ndarray) -> None:
        """Scaled-face differences -> scaled((x - n) mod 256), in place.

        Preprocessed faces are ``(x - offset) * scale`` of integer pixels, so ``delta / scale``
        is the integer ``x - n`` up to float rounding (far below 0.5): rounding recovers it exactly.
        """
        np.divide(delta, self._scale, out=delta)
        np.rint(delta, out=delta)
        np.mod(delta, np.float32(256), out=delta)
        np.subtract(delta, self._offset, out=delta)
        np.multiply(delta, self._scale, out=delta)


__all__ = ["FacePreprocessor", "NeutralNormaliser", "CropWindow", "EmptyCropError", "INTERPOLATIONS",
           "NEUTRAL_MODES"]
