"""Frame formats and decoding: received bytes -> an (H, W, 3) uint8 image and its channel order.

Formats are named as ROS 2 ``sensor_msgs`` names them, so a bridge node maps 1:1:

  ``"jpeg"``  a JPEG file (``sensor_msgs/CompressedImage.format``). Decoded with
             ``cv2.imdecode`` straight over the received buffer (``np.frombuffer``, no copy of the
             input); the result is a new (H, W, 3) uint8 array in **BGR** order.
  ``"bgr8"``  raw pixels, row-major, 3 bytes per pixel B, G, R (``sensor_msgs/Image.encoding``).
  ``"rgb8"``  raw pixels, R, G, B.

Raw frames are never copied: the image is a read-only-if-the-buffer-is **view** over the received
memory, so the caller must keep that memory alive and unchanged while the image is in use (the
ring buffer's slot does). An ``rgb8`` view stays RGB: nothing is reordered here; instead the
returned :class:`DecodedFrame` carries ``channel_order`` and every consumer (the MTCNN detector,
face preprocessing) takes it as an argument and reorders channels inside the copy it makes anyway
(HWC -> CHW), so no extra pass over the frame is spent on colour conversion.

Every failure is a :class:`~ugotme.runtime.errors.FrameDecodeError` naming what was wrong
(empty data, not a JPEG, truncated or corrupt JPEG, raw size not width * height * 3, unknown
format); ``None`` is never returned.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Optional, Union

import cv2
import numpy as np

from .errors import FrameDecodeError

log = logging.getLogger(__name__)

FORMAT_JPEG = "jpeg"
FORMAT_BGR8 = "bgr8"
FORMAT_RGB8 = "rgb8"
FRAME_FORMATS: tuple[str, ...] = (FORMAT_JPEG, FORMAT_BGR8, FORMAT_RGB8)
RAW_FORMATS: tuple[str, ...] = (FORMAT_BGR8, FORMAT_RGB8)

BGR = "BGR"
RGB = "RGB"
CHANNEL_ORDERS: tuple[str, ...] = (BGR, RGB)
_CHANNEL_ORDER = {FORMAT_JPEG: BGR, FORMAT_BGR8: BGR, FORMAT_RGB8: RGB}

# Largest frame we accept (both sides): guards against a header claiming a huge raw frame.
MAX_SIDE = 16384

_SOI = b"\xff\xd8"  # JPEG start-of-image marker
_EOI = b"\xff\xd9"  # end-of-image marker
_EOI_TAIL = 64  # some encoders pad after EOI; look for it within this many trailing bytes

Buffer = Union[bytes, bytearray, memoryview, np.ndarray]


@dataclass(frozen=True)
class DecodedFrame:
    """A decoded frame.

    image: (H, W, 3) uint8, channels in ``channel_order`` ("BGR" or "RGB"); a view over the
    received buffer for raw formats (possibly read-only), a fresh array for JPEG.
    """

    image: np.ndarray
    channel_order: str

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def width(self) -> int:
        return int(self.image.shape[1])


def normalise_format(fmt: str) -> str:
    """Map a format string to one of FRAME_FORMATS.

    Accepts the names above in any case, "jpg", and ROS ``CompressedImage`` strings such as
    ``"bgr8; jpeg compressed bgr8"``. Raises FrameDecodeError for anything else.
    """
    if not isinstance(fmt, str):
        raise FrameDecodeError(f"frame format must be a string, got {type(fmt).__name__}")
    name = fmt.strip().lower()
    if name in FRAME_FORMATS:
        return name
    if name == "jpg" or "jpeg compressed" in name:
        return FORMAT_JPEG
    raise FrameDecodeError(f"unknown frame format {fmt!r}; known: {FRAME_FORMATS}")


def channel_order_of(fmt: str) -> str:
    """The channel order of the image decode_frame returns for ``fmt``."""
    return _CHANNEL_ORDER[normalise_format(fmt)]


def _as_bytes_view(data: Buffer) -> np.ndarray:
    """A 1-D uint8 view over ``data`` (no copy)."""
    if isinstance(data, np.ndarray):
        if data.dtype != np.uint8:
            raise FrameDecodeError(f"frame array must be uint8, got {data.dtype}")
        if not data.flags.c_contiguous:
            raise FrameDecodeError("frame array must be C-contiguous (a view cannot be taken otherwise)")
        return data.reshape(-1)
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise FrameDecodeError(f"frame data must be bytes-like or a uint8 array, got {type(data).__name__}")
    try:
        return np.frombuffer(data, dtype=np.uint8)
    except (ValueError, TypeError) as exc:  # non-contiguous memoryview, odd itemsize
        raise FrameDecodeError(f"frame data cannot be viewed as bytes: {exc}") from exc


def _check_size(width: Optional[int], height: Optional[int]) -> tuple[int, int]:
    if width is None or height is None:
        raise FrameDecodeError("raw frames need width and height")
    if isinstance(width, bool) or isinstance(height, bool) or not (
            isinstance(width, (int, np.integer)) and isinstance(height, (int, np.integer))):
        raise FrameDecodeError(f"width/height must be integers, got {width!r} x {height!r}")
    if not (0 < width <= MAX_SIDE and 0 < height <= MAX_SIDE):
        raise FrameDecodeError(f"frame size {width}x{height} outside 1..{MAX_SIDE}")
    return int(width), int(height)


def _decode_jpeg(buf: np.ndarray, width: Optional[int], height: Optional[int]) -> np.ndarray:
    if buf[:2].tobytes() != _SOI:
        raise FrameDecodeError(f"not a JPEG: starts with {buf[:4].tobytes()!r}, expected FF D8")
    if _EOI not in buf[-_EOI_TAIL:].tobytes():
        raise FrameDecodeError(f"truncated JPEG: no end-of-image marker ({buf.size} bytes)")
    image = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if image is None or image.ndim != 3 or image.shape[2] != 3:
        raise FrameDecodeError(f"corrupt JPEG ({buf.size} bytes): OpenCV could not decode it")
    if (width is not None and image.shape[1] != width) or (height is not None and image.shape[0] != height):
        raise FrameDecodeError(
            f"JPEG is {image.shape[1]}x{image.shape[0]}, the message says {width}x{height}")
    return image


def decode_frame(data: Buffer, fmt: str, width: Optional[int] = None,
                 height: Optional[int] = None) -> DecodedFrame:
    """Decode one frame.

    data: the received bytes (bytes, bytearray, memoryview or a uint8 ndarray); never copied.
    fmt: one of FRAME_FORMATS (see normalise_format for accepted spellings).
    width, height: required for raw formats (the buffer must hold exactly width*height*3 bytes);
      optional for JPEG, where they are checked against the decoded size when given.
    Returns a DecodedFrame: image (H, W, 3) uint8 in 0..255, BGR for jpeg and bgr8, RGB for rgb8
    (raw formats: a view over ``data``).
    Raises FrameDecodeError on any problem.
    """
    fmt = normalise_format(fmt)
    buf = _as_bytes_view(data)
    if buf.size == 0:
        raise FrameDecodeError(f"empty {fmt} frame")
    if fmt == FORMAT_JPEG:
        return DecodedFrame(_decode_jpeg(buf, width, height), BGR)
    w, h = _check_size(width, height)
    expected = w * h * 3
    if buf.size != expected:
        raise FrameDecodeError(
            f"{fmt} frame of {w}x{h} needs {expected} bytes, got {buf.size}")
    return DecodedFrame(buf.reshape(h, w, 3), _CHANNEL_ORDER[fmt])


def to_rgb(image: np.ndarray, channel_order: str) -> np.ndarray:
    """(H, W, 3) uint8 in ``channel_order`` -> an RGB view (reversed channel stride; no copy)."""
    if channel_order == RGB:
        return image
    if channel_order == BGR:
        return image[:, :, ::-1]
    raise FrameDecodeError(f"unknown channel order {channel_order!r}; known: {CHANNEL_ORDERS}")


__all__ = ["FORMAT_JPEG", "FORMAT_BGR8", "FORMAT_RGB8", "FRAME_FORMATS", "RAW_FORMATS", "BGR", "RGB",
           "CHANNEL_ORDERS", "DecodedFrame", "decode_frame", "normalise_format", "channel_order_of",
           "to_rgb"]
