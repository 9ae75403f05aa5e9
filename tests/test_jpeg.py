"""Frame decoding (runtime/frames/decode.py): JPEG and raw frames, zero-copy views, typed errors."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from ugotme.runtime.errors import FrameDecodeError
from ugotme.runtime.frames import decode as J
from ugotme.runtime.frames.decode import (BGR, DEFAULT_MAX_PIXELS, FORMAT_BGR8, FORMAT_JPEG, FORMAT_RGB8, MAX_SIDE, RGB,
                                          channel_order_of, decode_frame, jpeg_size, normalise_format, to_rgb)


@pytest.fixture(scope="module")
def astronaut_bgr():
    from skimage import data

    return np.ascontiguousarray(data.astronaut()[:, :, ::-1])


@pytest.fixture(scope="module")
def jpeg_bytes(astronaut_bgr):
    ok, buf = cv2.imencode(".jpg", astronaut_bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return buf.tobytes()


def test_jpeg_decodes_to_bgr(astronaut_bgr, jpeg_bytes):
    for data in (jpeg_bytes, bytearray(jpeg_bytes), memoryview(jpeg_bytes), np.frombuffer(jpeg_bytes, np.uint8)):
        frame = decode_frame(data, FORMAT_JPEG)
        assert frame.channel_order == BGR and frame.image.dtype == np.uint8
        assert frame.image.shape == (512, 512, 3) and (frame.width, frame.height) == (512, 512)
        # quality-95 JPEG of the same BGR photo: close to it, and far from its RGB version
        diff = np.abs(frame.image.astype(int) - astronaut_bgr.astype(int)).mean()
        swapped = np.abs(frame.image.astype(int) - astronaut_bgr[:, :, ::-1].astype(int)).mean()
        assert diff < 3.0 < swapped
    assert decode_frame(jpeg_bytes, "jpeg", width=512, height=512).width == 512


def test_jpeg_view_of_a_larger_message(jpeg_bytes):
    message = bytearray(b"HEADER" + jpeg_bytes + b"TRAILER")
    view = memoryview(message)[6:6 + len(jpeg_bytes)]
    assert decode_frame(view, "jpeg").image.shape == (512, 512, 3)


def test_raw_frames_are_views_not_copies():
    h, w = 6, 8
    buf = bytearray(np.arange(h * w * 3, dtype=np.uint8).tobytes())
    frame = decode_frame(buf, FORMAT_BGR8, width=w, height=h)
    assert frame.channel_order == BGR and frame.image.shape == (h, w, 3)
    assert np.shares_memory(frame.image, np.frombuffer(buf, np.uint8))
    buf[0] = 200  # the image follows the buffer: it is a view
    assert frame.image[0, 0, 0] == 200
    assert frame.image[1, 2].tolist() == [(1 * w + 2) * 3 + k for k in range(3)]
    ro = decode_frame(bytes(buf), FORMAT_RGB8, width=w, height=h)
    assert ro.channel_order == RGB and not ro.image.flags.writeable
    arr = np.frombuffer(buf, np.uint8).reshape(h, w, 3)
    assert decode_frame(arr, "bgr8", w, h).image.base is not None
    rgb = to_rgb(frame.image, BGR)
    assert np.shares_memory(rgb, frame.image) and rgb[0, 0, 2] == 200
    assert to_rgb(ro.image, RGB) is ro.image


def test_raw_frame_inside_a_larger_message():
    payload = np.arange(4 * 5 * 3, dtype=np.uint8).tobytes()
    msg = bytearray(b"xx" + payload)
    frame = decode_frame(memoryview(msg)[2:], "rgb8", width=5, height=4)
    assert frame.image[0, 0].tolist() == [0, 1, 2]
    assert np.shares_memory(frame.image, np.frombuffer(msg, np.uint8))


@pytest.mark.parametrize("name, expected", [("JPEG", "jpeg"), ("jpg", "jpeg"), (" bgr8 ", "bgr8"),
                                            ("rgb8; jpeg compressed bgr8", "jpeg"), ("RGB8", "rgb8")])
def test_format_names(name, expected):
    assert normalise_format(name) == expected


def test_channel_order_of():
    assert (channel_order_of("jpeg"), channel_order_of("bgr8"), channel_order_of("rgb8")) == (BGR, BGR, RGB)


def test_corrupt_and_truncated_jpeg(jpeg_bytes):
    cases = {
        "empty": b"",
        "truncated half": jpeg_bytes[: len(jpeg_bytes) // 2],
        "truncated end marker": jpeg_bytes[:-2],
        "not a jpeg": b"\x89PNG\r\n\x1a\n" + bytes(100),
        "zeros inside markers": jpeg_bytes[:2] + bytes(500) + jpeg_bytes[-2:],
        "random body": jpeg_bytes[:2] + np.random.default_rng(0).integers(0, 256, 4000, dtype=np.uint8).tobytes()
        + jpeg_bytes[-2:],
        "one byte": b"\xff",
    }
    for what, data in cases.items():
        with pytest.raises(FrameDecodeError):
            decode_frame(data, "jpeg")
            pytest.fail(f"{what} decoded")
    damaged = bytearray(jpeg_bytes)
    damaged[600:2000] = bytes(1400)  # entropy-coded data zeroed
    with pytest.raises(FrameDecodeError, match="corrupt"):
        decode_frame(bytes(damaged), "jpeg")


def test_jpeg_size_mismatch(jpeg_bytes):
    with pytest.raises(FrameDecodeError, match="512x512"):
        decode_frame(jpeg_bytes, "jpeg", width=1280, height=720)


@pytest.mark.parametrize("size, w, h", [(6 * 8 * 3 - 1, 8, 6), (6 * 8 * 3 + 3, 8, 6), (0, 8, 6),
                                        (144, None, 6), (144, 8, None), (144, 0, 18), (144, -8, -6),
                                        (144, 8.0, 6), (144, True, 48)])
def test_wrong_raw_size(size, w, h):
    with pytest.raises(FrameDecodeError):
        decode_frame(bytes(size), "bgr8", width=w, height=h)


@pytest.mark.parametrize("data, fmt", [(b"abc", "png"), (b"abc", "yuv422"), (b"abc", ""), (b"abc", None),
                                       (np.zeros(12, np.float32), "bgr8"), (np.zeros((4, 6), np.uint8)[:, ::2], "bgr8"),
                                       ("not bytes", "jpeg"), (12345, "bgr8")])
def test_bad_format_or_buffer(data, fmt):
    with pytest.raises(FrameDecodeError):
        decode_frame(data, fmt, width=2, height=2)


def test_errors_never_return_none(jpeg_bytes):
    # a FrameDecodeError is also a ValueError, so generic callers can catch it
    with pytest.raises(ValueError):
        decode_frame(jpeg_bytes[:100], "jpeg")


def _header_only(width: int, height: int, marker: int = 0xC0) -> bytes:
    """SOI, a JFIF APP0, a frame header claiming width x height, EOI: no image data at all."""
    app0 = b"\xff\xe0\x00\x10JFIF\x00\x01\x01\x00\x00\x01\x00\x01\x00\x00"
    sof = bytes([0xFF, marker, 0x00, 0x11, 8]) + height.to_bytes(2, "big") + width.to_bytes(2, "big") \
        + b"\x03\x01\x22\x00\x02\x11\x01\x03\x11\x01"
    return b"\xff\xd8" + app0 + sof + b"\xff\xd9"


def test_jpeg_size_reads_the_frame_header(jpeg_bytes):
    assert jpeg_size(jpeg_bytes) == (512, 512)
    assert jpeg_size(memoryview(jpeg_bytes)) == (512, 512)
    progressive = cv2.imencode(".jpg", np.zeros((30, 70, 3), np.uint8), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1]
    assert jpeg_size(progressive.tobytes()) == (70, 30)
    assert jpeg_size(_header_only(65535, 3, marker=0xC2)) == (65535, 3)
    for bad in (b"", b"\xff\xd8", b"\xff\xd8\x00\x00", b"\xff\xd8\xff\xda\x00\x04", _header_only(0, 5),
                _header_only(5, 5)[:-8], b"\xff\xd8\xff\xe0\xff\xff" + bytes(10)):
        with pytest.raises(FrameDecodeError):
            jpeg_size(bad)


def test_size_limits_hold_before_decoding(monkeypatch):
    """Each side <= MAX_SIDE and at most max_pixels for every format; a JPEG claiming more is refused
    from its header, without cv2.imdecode ever running (a decompression bomb is never decoded)."""
    wide = cv2.imencode(".jpg", np.zeros((16, MAX_SIDE + 1, 3), np.uint8))[1].tobytes()
    tall = cv2.imencode(".jpg", np.zeros((MAX_SIDE + 1, 16, 3), np.uint8))[1].tobytes()
    calls = []
    real = cv2.imdecode
    monkeypatch.setattr(J.cv2, "imdecode", lambda *a: calls.append(1) or real(*a))
    for data in (wide, tall, _header_only(65535, 65535), _header_only(MAX_SIDE, MAX_SIDE)):
        with pytest.raises(FrameDecodeError, match="outside|exceeds"):
            decode_frame(data, "jpeg")
    assert calls == []
    ok = cv2.imencode(".jpg", np.zeros((40, 50, 3), np.uint8))[1].tobytes()
    with pytest.raises(FrameDecodeError, match="2000 pixels exceeds the limit of 1999"):
        decode_frame(ok, "jpeg", max_pixels=1999)
    assert calls == []
    assert decode_frame(ok, "jpeg", max_pixels=2000).image.shape == (40, 50, 3) and calls == [1]
    with pytest.raises(FrameDecodeError, match="exceeds"):
        decode_frame(bytes(40 * 50 * 3), "bgr8", width=50, height=40, max_pixels=1999)
    with pytest.raises(FrameDecodeError, match="outside"):
        decode_frame(bytes(3 * (MAX_SIDE + 1)), "rgb8", width=MAX_SIDE + 1, height=1)
    assert DEFAULT_MAX_PIXELS == 8192 * 8192


def test_an_8192_square_jpeg_is_within_the_default_limits():
    big = cv2.imencode(".jpg", np.zeros((8192, 8192, 3), np.uint8))[1].tobytes()
    assert jpeg_size(big) == (8192, 8192)
    frame = decode_frame(big, "jpeg")
    assert frame.width == frame.height == 8192
