"""Frame ring buffer: slots, overwrite, timestamp windows, zero-copy reads, no per-frame allocation."""

from __future__ import annotations

import threading
import tracemalloc

import cv2
import numpy as np
import pytest
from skimage import data as skdata

from ugotme.runtime.errors import FrameDecodeError
from ugotme.runtime.frames.decode import decode_frame
from ugotme.runtime.frames.ring import FrameRing


@pytest.fixture(scope="module")
def jpeg_bytes() -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(skdata.astronaut(), cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


def test_push_and_read_back_zero_copy(jpeg_bytes):
    ring = FrameRing(capacity=4, max_bytes_per_slot=len(jpeg_bytes) + 10)
    idx = ring.push(jpeg_bytes, 1.0, seq=7)
    (ref,) = ring.window(0.0, 2.0)
    assert (ref.index, ref.seq, ref.timestamp, ref.fmt, ref.nbytes) == (idx, 7, 1.0, "jpeg", len(jpeg_bytes))
    view = ring.data(ref)
    assert isinstance(view, memoryview) and view.tobytes() == jpeg_bytes
    arr = np.frombuffer(view, dtype=np.uint8)
    assert np.shares_memory(arr, ring._store)  # the slot itself, not a copy
    frame = decode_frame(view, ref.fmt)
    assert frame.image.shape == (512, 512, 3)
    assert ring.is_current(ref)


def test_overwrites_oldest_and_detects_overwrite():
    ring = FrameRing(capacity=3, max_bytes_per_slot=16)
    for i in range(3):
        ring.push(bytes([i]) * 4, float(i), seq=i)
    first = ring.window(0.0, 0.0)[0]
    ring.push(b"\x09" * 4, 3.0, seq=3)  # overwrites slot of frame 0
    assert not ring.is_current(first)
    assert [r.seq for r in ring.window(-1, 10)] == [1, 2, 3]
    refs, lost = ring.refs_since(0)
    assert lost == 1 and [r.seq for r in refs] == [1, 2, 3]
    assert len(ring) == 3


def test_window_selects_by_timestamp_and_handles_out_of_order():
    ring = FrameRing(capacity=10, max_bytes_per_slot=8)
    for seq, ts in enumerate([1.0, 2.0, 3.0, 2.5, 4.0]):  # 2.5 arrives late
        ring.push(b"x", ts, seq=seq)
    assert ring.out_of_order == 1
    assert [r.timestamp for r in ring.window(2.0, 3.0)] == [2.0, 2.5, 3.0]
    assert ring.window(5.0, 6.0) == []
    assert ring.time_span() == (1.0, 4.0)


def test_refusals_are_errors_and_counted_and_keep_buffered_frames():
    ring = FrameRing(capacity=4, max_bytes_per_slot=8)
    ring.push(b"good", 1.0, seq=0)
    with pytest.raises(FrameDecodeError, match="exceeds"):
        ring.push(b"x" * 9, 2.0, seq=1)
    with pytest.raises(FrameDecodeError, match="empty"):
        ring.push(b"", 2.0, seq=1)
    with pytest.raises(FrameDecodeError, match="finite"):
        ring.push(b"x", float("nan"), seq=1)
    with pytest.raises(FrameDecodeError, match="width"):
        ring.push(b"x" * 5, 2.0, seq=1, fmt="bgr8", width=1, height=1)
    with pytest.raises(FrameDecodeError, match="format"):
        ring.push(b"x", 2.0, seq=1, fmt="png")
    with pytest.raises(FrameDecodeError):
        ring.push(12345, 2.0, seq=1)  # type: ignore[arg-type]
    assert ring.refused == 6
    (ref,) = ring.window(0, 10)
    assert ring.data(ref).tobytes() == b"good"


def test_raw_frames_are_viewed_in_place():
    ring = FrameRing(capacity=2, max_bytes_per_slot=4 * 3 * 3)
    img = np.arange(36, dtype=np.uint8).reshape(3, 4, 3)
    ring.push(img, 0.5, seq=0, fmt="bgr8", width=4, height=3)
    (ref,) = ring.window(0, 1)
    frame = decode_frame(ring.data(ref), ref.fmt, ref.width, ref.height)
    assert np.array_equal(frame.image, img) and np.shares_memory(frame.image, ring._store)


def test_no_per_frame_allocation_in_steady_state(jpeg_bytes):
    ring = FrameRing(capacity=64, max_bytes_per_slot=len(jpeg_bytes))
    frames = [jpeg_bytes, bytearray(jpeg_bytes), memoryview(jpeg_bytes),
              np.frombuffer(jpeg_bytes, dtype=np.uint8)]
    for i in range(200):  # warm-up: every slot written, code paths exercised
        ring.push(frames[i % 4], i * 0.04, seq=i)
    tracemalloc.start()
    try:
        before = tracemalloc.take_snapshot()
        base, _ = tracemalloc.get_traced_memory()
        for i in range(200, 2200):
            ring.push(frames[i % 4], i * 0.04, seq=i)
        after, _ = tracemalloc.get_traced_memory()
        growth = after - base
        stats = tracemalloc.take_snapshot().compare_to(before, "lineno")
    finally:
        tracemalloc.stop()
    assert growth < 4096, [str(s) for s in stats[:5]]
    assert ring.pushed == 2200


def test_one_writer_many_readers_thread_safety():
    ring = FrameRing(capacity=8, max_bytes_per_slot=64)
    stop = threading.Event()
    bad: list[str] = []

    def reader() -> None:
        while not stop.is_set():
            for ref in ring.window(-1e9, 1e9):
                payload = ring.data(ref).tobytes()
                if ring.is_current(ref) and payload != ref.seq.to_bytes(4, "little") * 16:
                    bad.append(f"slot {ref.slot} seq {ref.seq}")

    threads = [threading.Thread(target=reader) for _ in range(2)]
    for t in threads:
        t.start()
    for i in range(3000):
        ring.push(i.to_bytes(4, "little") * 16, i * 0.01, seq=i)
    stop.set()
    for t in threads:
        t.join()
    assert not bad, bad[:5]
    assert [r.seq for r in ring.window(-1e9, 1e9)] == list(range(2992, 3000))


def test_wait_for_push_times_out_and_wakes():
    ring = FrameRing(capacity=2, max_bytes_per_slot=4)
    assert not ring.wait_for_push(0, 0.01)
    threading.Timer(0.05, lambda: ring.push(b"x", 0.0, 0)).start()
    assert ring.wait_for_push(0, 5.0)


def _resident_kb(address: int) -> int:
    """Rss (kB) of the mapping that starts at ``address`` (/proc/self/smaps)."""
    with open("/proc/self/smaps") as f:
        inside = False
        for line in f:
            head = line.split()[0]
            if "-" in head and len(line.split()) >= 5 and all(c in "0123456789abcdef-" for c in head):
                lo = int(head.split("-")[0], 16)
                inside = lo == address
            elif inside and line.startswith("Rss:"):
                return int(line.split()[1])
    raise AssertionError("ring mapping not found in /proc/self/smaps")


@pytest.mark.skipif(not hasattr(__import__("mmap"), "MADV_DONTNEED"), reason="needs madvise")
def test_resident_size_follows_the_frames_now_buffered():
    """Large frames then small ones in every slot: the pages past the small frames are given
    back, so residency does not stay at the largest frame each slot ever held."""
    slot = 256 * 1024 + 100  # not a page multiple: the page shared by two slots is kept
    ring = FrameRing(capacity=32, max_bytes_per_slot=slot)
    address = ring._store.ctypes.data
    big, small = bytes(range(256)) * 800, b"\x07" * 10_000  # 204,800 and 10,000 bytes
    for i in range(32):
        ring.push(big, i * 0.04, seq=i)
    full = _resident_kb(address)
    assert full >= 32 * 200  # 32 slots x ~200 kB resident
    for i in range(32, 64):
        ring.push(small, i * 0.04, seq=i)
    after = _resident_kb(address)
    assert after <= 32 * 16  # 10 kB spans at most 4 pages of a slot (before: 200 kB each)
    refs, _ = ring.refs_since(32)
    assert all(bytes(ring.data(r)) == small for r in refs)  # neighbours untouched
    ring.push(big, 64 * 0.04, seq=64)  # a released page is zero-filled and rewritten
    assert bytes(ring.data(ring.refs_since(64)[0][0])) == big
