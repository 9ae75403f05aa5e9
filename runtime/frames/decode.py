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

Size limits hold for every format before anything is decoded or allocated: each side at most
``MAX_SIDE`` pixels and the frame at most ``max_pixels`` pixels (``DEFAULT_MAX_PIXELS``,
configurable). For JPEG the size is read from the frame header (SOF marker) by ``jpeg_size``
before ``cv2.imdecode`` runs, so a small file claiming a huge image (a decompression bomb) is
refused without being decoded.

Every failure is a :class:`~ugotme.runtime.errors.FrameDecodeError` naming what was wrong
(empty data, not a JPEG, truncated or corrupt JPEG, too large, raw size not width * height * 3,
unknown format); ``None`` is never returned.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Optional, Union

import cv2
import numpy as np

from ugotme.frame_formats import (DEFAULT_MAX_PIXELS, FORMAT_BGR8, FORMAT_JPEG, FORMAT_RGB8, FRAME_FORMATS, MAX_SIDE,
                                  RAW_FORMATS)

from ugotme.runtime.errors import FrameDecodeError

log = logging.getLogger(__name__)


BGR = "BGR"
RGB = "RGB"
CHANNEL_ORDERS: tuple[str, ...] = (BGR, RGB)
_CHANNEL_ORDER = {FORMAT_JPEG: BGR, FORMAT_BGR8: BGR, FORMAT_RGB8: RGB}


_SOI = b"\xff\xd8"  # JPEG start-of-image marker
_EOI = b"\xff\xd9"  # end-of-image marker
_EOI_TAIL = 64  # some encoders pad after EOI; look for it within this many trailing bytes
# Start-of-frame markers (baseline, extended, progressive, lossless; Huffman and arithmetic):
# C0-C3, C5-C7, C9-CB, CD-CF. C4 (DHT), C8 (JPG) and CC (DAC) are not frame headers.
_SOF_MARKERS = frozenset((0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF))
_STANDALONE = frozenset((0x01, *range(0xD0, 0xD8)))  # TEM, RST0-7: no length field
_SOS, _EOI_MARKER = 0xDA, 0xD9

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


def _is_int(value: object) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def check_frame_size(width: object, height: object, max_pixels: int = DEFAULT_MAX_PIXELS) -> tuple[int, int]:
    """(width, height) as ints when both are integers in 1..MAX_SIDE and width * height <=
    ``max_pixels``; FrameDecodeError otherwise."""
    if not (_is_int(width) and _is_int(height)):
        raise FrameDecodeError(f"width/height must be integers, got {type(width).__name__} x "
                               f"{type(height).__name__}")
    w, h = int(width), int(height)  # type: ignore[call-overload]
    if not (0 < w <= MAX_SIDE and 0 < h <= MAX_SIDE):
        raise FrameDecodeError(f"frame size {w}x{h} outside 1..{MAX_SIDE} per side")
    if w * h > max_pixels:
        raise FrameDecodeError(f"frame of {w}x{h} = {w * h} pixels exceeds the limit of {max_pixels} pixels")
    return w, h


def _check_size(width: Optional[int], height: Optional[int], max_pixels: int) -> tuple[int, int]:
    if width is None or height is None:
        raise FrameDecodeError("raw frames need width and height")
    return check_frame_size(width, height, max_pixels)


def jpeg_size(data: Buffer) -> tuple[int, int]:
    """(width, height) from a JPEG's frame header (its first SOF marker), without decoding.

    Walks the marker segments from the start-of-image marker up to the first SOF; strict: a byte
    that is not a marker where one must be, a segment running past the data, or a scan (SOS) or
    end-of-image before any frame header raise FrameDecodeError. Cost: one step per segment.
    """
    buf = _as_bytes_view(data)
    n = int(buf.size)
    if n < 4 or buf[0] != 0xFF or buf[1] != 0xD8:
        raise FrameDecodeError(f"not a JPEG: starts with {buf[:4].tobytes()!r}, expected FF D8")
    i = 2
    while True:
        if i >= n or buf[i] != 0xFF:
            raise FrameDecodeError(f"corrupt JPEG: no marker at byte {i} before the frame header")
        while i < n and buf[i] == 0xFF:  # fill bytes may precede a marker
            i += 1
        if i >= n:
            raise FrameDecodeError("truncated JPEG: ends before the frame header")
        marker = int(buf[i])
        i += 1
        if marker in _STANDALONE:
            continue
        if marker in (_SOS, _EOI_MARKER, 0xD8):
            raise FrameDecodeError(f"corrupt JPEG: marker FF {marker:02X} before any frame header")
        if i + 2 > n:
            raise FrameDecodeError("truncated JPEG: ends inside a segment length")
        length = (int(buf[i]) << 8) | int(buf[i + 1])
        if length < 2 or i + length > n:
            raise FrameDecodeError(f"corrupt JPEG: segment FF {marker:02X} of length {length} at byte "
                                   f"{i} does not fit the {n} bytes")
        if marker in _SOF_MARKERS:
            if length < 8:
                raise FrameDecodeError(f"corrupt JPEG: frame header of {length} bytes")
            height = (int(buf[i + 3]) << 8) | int(buf[i + 4])
            width = (int(buf[i + 5]) << 8) | int(buf[i + 6])
            if width == 0 or height == 0:
                raise FrameDecodeError(f"JPEG frame header says {width}x{height} (a zero side is not "
                                       "supported)")
            return width, height
        i += length


def _decode_jpeg(buf: np.ndarray, width: Optional[int], height: Optional[int], max_pixels: int) -> np.ndarray:
    if buf[:2].tobytes() != _SOI:
        raise FrameDecodeError(f"not a JPEG: starts with {buf[:4].tobytes()!r}, expected FF D8")
    if _EOI not in buf[-_EOI_TAIL:].tobytes():
        raise FrameDecodeError(f"truncated JPEG: no end-of-image marker ({buf.size} bytes)")
    check_frame_size(*jpeg_size(buf), max_pixels)  # before cv2 allocates anything
    image = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if image is None or image.ndim != 3 or image.shape[2] != 3:
        raise FrameDecodeError(f"corrupt JPEG ({buf.size} bytes): OpenCV could not decode it")
    if (width is not None and image.shape[1] != width) or (height is not None and image.shape[0] != height):
        raise FrameDecodeError(
            f"JPEG is {image.shape[1]}x{image.shape[0]}, the message says {width}x{height}")
    return image


def decode_frame(data: Buffer, fmt: str, width: Optional[int] = None,
                 height: Optional[int] = None, max_pixels: int = DEFAULT_MAX_PIXELS) -> DecodedFrame:
    """Decode one frame.

    data: the received bytes (bytes, bytearray, memoryview or a uint8 ndarray); never copied.
    fmt: one of FRAME_FORMATS (see normalise_format for accepted spellings).
    width, height: required for raw formats (the buffer must hold exactly width*height*3 bytes);
      optional for JPEG, where they are checked against the decoded size when given.
    max_pixels: the largest frame accepted (each side is at most MAX_SIDE as well), checked before
      decoding (for JPEG from its frame header).
    Returns a DecodedFrame: image (H, W, 3) uint8 in 0..255, BGR for jpeg and bgr8, RGB for rgb8
    (raw formats: a view over ``data``).
    Raises FrameDecodeError on any problem.
    """
    fmt = normalise_format(fmt)
    buf = _as_bytes_view(data)
    if buf.size == 0:
        raise FrameDecodeError(f"empty {fmt} frame")
    if fmt == FORMAT_JPEG:
        return DecodedFrame(_decode_jpeg(buf, width, height, max_pixels), BGR)
    w, h = _check_size(width, height, max_pixels)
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
           "CHANNEL_ORDERS", "MAX_SIDE", "DEFAULT_MAX_PIXELS", "DecodedFrame", "decode_frame",
           "normalise_format", "channel_order_of", "check_frame_size", "jpeg_size", "to_rgb"]
