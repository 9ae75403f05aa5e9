"""The frame ring buffer: T preallocated slots of received frame bytes with their timestamps.

One writer thread (the frame receiver) pushes; readers (the vision worker, the turn path) select
frames by acquisition timestamp and read them as zero-copy ``memoryview`` slices of the slot.

* Storage is one ``(capacity, max_bytes_per_slot)`` uint8 array allocated once over an anonymous
  ``mmap`` with 4 KiB pages: only the bytes frames really use become resident (measured: +45 MB for
  640 720p JPEGs). A plain ``np.zeros`` of this size is backed by transparent huge pages here, so
  each 2 MiB page a 70 KB frame touches became resident (the whole 671 MB ring). A push copies the
  frame once into its slot and writes the metadata into preallocated arrays: no per-frame
  allocation in steady state. When a frame is smaller than the one its slot held, the whole pages
  past its end are given back (``MADV_DONTNEED``), so the resident size follows the frames now
  buffered rather than creeping up to the largest frame each slot ever held.
* The oldest slot is overwritten when the ring is full. Every push gets an increasing ``index``;
  the slot remembers the index that wrote it (its generation). A reader holding a :class:`FrameRef`
  checks :meth:`FrameRing.is_current` after it has finished with the bytes (or with any view
  derived from them): False means the slot was overwritten while it was reading, and the result
  must be discarded.
* Timestamps need not arrive in order: frames are stored as they come and :meth:`window` selects
  by timestamp and returns them sorted by (timestamp, index). Out-of-order pushes are counted.
* A frame larger than ``max_bytes_per_slot`` (or empty, or with a non-finite timestamp, a ``seq``
  outside 0..2**63-1, a side over ``jpeg.MAX_SIDE`` or more than ``max_pixels`` pixels (a JPEG's
  size is read from its header, nothing is decoded here), or a raw frame whose size is not
  width * height * 3) is refused with FrameDecodeError and counted, never silently truncated;
  nothing already buffered is touched.
"""

from __future__ import annotations

import logging
import math
import mmap
import threading
from dataclasses import dataclass
from typing import Callable, Optional, Union

import numpy as np

from ugotme.runtime.errors import FrameDecodeError
from ugotme.runtime.frames.decode import (DEFAULT_MAX_PIXELS, FRAME_FORMATS, RAW_FORMATS, check_frame_size, jpeg_size,
                                          normalise_format)

log = logging.getLogger(__name__)

DEFAULT_CAPACITY = 640  # 25.6 s at 25 FPS
DEFAULT_MAX_FRAME_BYTES = 1 << 20  # 1 MiB: a 1280x720 JPEG is ~100-250 KB; raw frames need more
SEQ_MAX = 2**63 - 1  # sequence numbers are stored as int64

Buffer = Union[bytes, bytearray, memoryview, np.ndarray]

__all__ = ["FrameRing", "FrameRef", "DEFAULT_CAPACITY", "DEFAULT_MAX_FRAME_BYTES"]


@dataclass(frozen=True)
class FrameRef:
    """One buffered frame as a reader sees it. ``index`` is the push number (= slot generation)."""

    slot: int
    index: int
    timestamp: float
    seq: int
    fmt: str
    width: Optional[int]
    height: Optional[int]
    nbytes: int


class FrameRing:
    """Fixed-capacity ring of encoded (or raw) frames; thread-safe for one writer and many readers."""

    def __init__(self, capacity: int = DEFAULT_CAPACITY,
                 max_bytes_per_slot: int = DEFAULT_MAX_FRAME_BYTES,
                 max_pixels: int = DEFAULT_MAX_PIXELS) -> None:
        if capacity < 1 or max_bytes_per_slot < 1 or max_pixels < 1:
            raise ValueError(f"capacity {capacity}, max_bytes_per_slot {max_bytes_per_slot} and "
                             f"max_pixels {max_pixels} must be >= 1")
        self.capacity = int(capacity)
        self.max_bytes_per_slot = int(max_bytes_per_slot)
        self.max_pixels = int(max_pixels)  # readers decode with the same limit
        self._mmap = mmap.mmap(-1, self.capacity * self.max_bytes_per_slot)
        if hasattr(mmap, "MADV_NOHUGEPAGE"):  # keep residency to the pages frames really touch
            self._mmap.madvise(mmap.MADV_NOHUGEPAGE)
        self._can_release = hasattr(mmap, "MADV_DONTNEED")
        self._store = np.frombuffer(self._mmap, dtype=np.uint8).reshape(
            self.capacity, self.max_bytes_per_slot)
        self._flat = memoryview(self._store.reshape(-1))
        self._ts = np.zeros(self.capacity, dtype=np.float64)
        self._seq = np.zeros(self.capacity, dtype=np.int64)
        self._nbytes = np.zeros(self.capacity, dtype=np.int64)
        self._width = np.zeros(self.capacity, dtype=np.int64)  # 0: not given
        self._height = np.zeros(self.capacity, dtype=np.int64)
        self._fmt = np.zeros(self.capacity, dtype=np.int8)
        self._gen = np.full(self.capacity, -1, dtype=np.int64)  # -1: empty or being written
        self._cond = threading.Condition(threading.Lock())
        self._next = 0  # index of the next push
        self._last_ts = -math.inf
        self.pushed = 0
        self.refused = 0  # oversized / empty / bad timestamp / bad raw size
        self.out_of_order = 0  # pushes whose timestamp is older than the newest seen

    @property
    def received(self) -> int:
        """Frames offered to push, stored or refused."""
        return self.pushed + self.refused

    # --- writer --------------------------------------------------------------------------
    def push(self, data: Buffer, timestamp: float, seq: int, fmt: str = "jpeg",
             width: Optional[int] = None, height: Optional[int] = None) -> int:
        """Copy one frame into the oldest slot. Returns its index. Raises FrameDecodeError if refused.

        data: the frame bytes (bytes-like or C-contiguous uint8 array), copied once.
        timestamp: acquisition time in seconds (finite). fmt: see jpeg.FRAME_FORMATS.
        """
        try:
            mv, timestamp, code = self._check(data, timestamp, seq, fmt, width, height)
        except FrameDecodeError:
            with self._cond:
                self.refused += 1
            raise
        return self._write(mv, timestamp, seq, code, width, height)

    def _check(self, data: Buffer, timestamp: float, seq: int, fmt: str, width: Optional[int],
               height: Optional[int]) -> tuple[memoryview, float, int]:
        """The frame as the ring stores it (bytes, stamp, format code), or FrameDecodeError: what
        can be told without decoding (size, stamp, seq, raw size, a JPEG's header dimensions)."""
        try:
            code = FRAME_FORMATS.index(normalise_format(fmt))
            mv = memoryview(data)
            if mv.format != "B" or mv.ndim != 1 or not mv.c_contiguous:
                mv = mv.cast("B") if mv.c_contiguous else None
            if mv is None:
                raise FrameDecodeError("frame data must be C-contiguous")
            n = mv.nbytes
            if n == 0:
                raise FrameDecodeError("empty frame")
            if n > self.max_bytes_per_slot:
                raise FrameDecodeError(
                    f"frame of {n} bytes exceeds the ring's slot size {self.max_bytes_per_slot} "
                    "(raise max_frame_bytes)")
            try:
                timestamp = float(timestamp)
            except (TypeError, ValueError):
                timestamp = math.nan
            if not math.isfinite(timestamp):
                raise FrameDecodeError(f"frame timestamp {timestamp!r} is not a finite number")
            if isinstance(seq, bool) or not isinstance(seq, (int, np.integer)) or not 0 <= seq <= SEQ_MAX:
                raise FrameDecodeError(f"frame seq must be an integer in 0..{SEQ_MAX}")
            fmt_name = FRAME_FORMATS[code]
            if fmt_name in RAW_FORMATS:
                if width is None or height is None:
                    raise FrameDecodeError(f"{fmt_name} frames need width and height")
                w, h = check_frame_size(width, height, self.max_pixels)
                if w * h * 3 != n:
                    raise FrameDecodeError(f"{fmt_name} frame of {w}x{h} needs width*height*3 = "
                                           f"{w * h * 3} bytes, got {n}")
            else:  # JPEG: a given width/height is checked against the image when it is decoded
                check_frame_size(1 if width is None else width, 1 if height is None else height,
                                 self.max_pixels)
                try:
                    size = jpeg_size(mv)
                except FrameDecodeError:
                    pass  # corrupt: stored, then found and counted by the decoder like any corrupt JPEG
                else:
                    check_frame_size(*size, self.max_pixels)  # refused before anyone decodes it
        except TypeError as exc:
            raise FrameDecodeError(f"frame data is not bytes-like: {exc}") from exc
        return mv, timestamp, code

    def _write(self, mv: memoryview, timestamp: float, seq: int, code: int, width: Optional[int],
               height: Optional[int]) -> int:
        """Copy a checked frame into the oldest slot; returns its index."""
        n = mv.nbytes
        with self._cond:
            index = self._next
            slot = index % self.capacity
            self._gen[slot] = -1  # readers of the old frame now see it as overwritten
            off = slot * self.max_bytes_per_slot
            self._flat[off:off + n] = mv
            self._release(off, n, int(self._nbytes[slot]))
            self._ts[slot] = timestamp
            self._seq[slot] = seq
            self._nbytes[slot] = n
            self._width[slot] = width or 0
            self._height[slot] = height or 0
            self._fmt[slot] = code
            self._gen[slot] = index
            self._next = index + 1
            self.pushed += 1
            if timestamp < self._last_ts:
                self.out_of_order += 1
            else:
                self._last_ts = timestamp
            self._cond.notify_all()
        return index

    def _release(self, off: int, n: int, previous: int) -> None:
        """Give back the pages lying wholly between the new frame's end and the old one's (a
        page shared with the next slot, when slots are not page multiples, is kept)."""
        if not self._can_release or previous <= n:
            return
        page = mmap.PAGESIZE
        lo = -(-(off + n) // page) * page
        hi = -(-(off + previous) // page) * page
        if hi > off + self.max_bytes_per_slot:  # that last page is shared with the next slot
            hi = (off + self.max_bytes_per_slot) // page * page
        if hi > lo:
            self._mmap.madvise(mmap.MADV_DONTNEED, lo, hi - lo)

    # --- readers -------------------------------------------------------------------------
    @property
    def next_index(self) -> int:
        """The index the next push will get (pushes so far)."""
        return self._next

    def _ref(self, slot: int) -> FrameRef:
        w, h = int(self._width[slot]), int(self._height[slot])
        return FrameRef(slot, int(self._gen[slot]), float(self._ts[slot]), int(self._seq[slot]),
                        FRAME_FORMATS[int(self._fmt[slot])], w or None, h or None, int(self._nbytes[slot]))

    def refs_since(self, index: int) -> tuple[list[FrameRef], int]:
        """Frames pushed with index >= ``index`` still in the ring, in push order.

        Returns (refs, lost): ``lost`` counts pushes >= index already overwritten.
        """
        with self._cond:
            first = max(index, self._next - self.capacity)
            lost = max(0, first - index)
            refs = [self._ref(i % self.capacity) for i in range(first, self._next)
                    if self._gen[i % self.capacity] == i]
        return refs, lost

    def window(self, start: float, end: float) -> list[FrameRef]:
        """Frames with start <= timestamp <= end, sorted by (timestamp, index)."""
        with self._cond:
            valid = self._gen >= 0
            sel = np.flatnonzero(valid & (self._ts >= start) & (self._ts <= end))
            order = np.lexsort((self._gen[sel], self._ts[sel]))
            return [self._ref(int(s)) for s in sel[order]]

    def time_span(self) -> Optional[tuple[float, float]]:
        """(oldest, newest) timestamp buffered, or None when empty."""
        with self._cond:
            valid = self._gen >= 0
            if not valid.any():
                return None
            return float(self._ts[valid].min()), float(self._ts[valid].max())

    def mean_interval(self) -> Optional[float]:
        """Mean seconds between the buffered frames' stamps, or None with fewer than two."""
        with self._cond:
            valid = self._gen >= 0
            n = int(valid.sum())
            if n < 2:
                return None
            ts = self._ts[valid]
            return float(ts.max() - ts.min()) / (n - 1)

    def data(self, ref: FrameRef) -> memoryview:
        """The frame's bytes as a zero-copy view of its slot (check is_current when done)."""
        off = ref.slot * self.max_bytes_per_slot
        return self._flat[off:off + ref.nbytes]

    def is_current(self, ref: FrameRef) -> bool:
        """False when the slot has been (or is being) overwritten since ``ref`` was taken."""
        return int(self._gen[ref.slot]) == ref.index

    def wait_for_push(self, index: int, timeout: float, wake_if: Callable[[], bool] = lambda: False) -> bool:
        """Block until a frame with index >= ``index`` has been pushed (True), ``wake_if()`` holds
        (tested under the ring's lock, after every ``wake``) or timeout (False)."""
        with self._cond:
            return self._cond.wait_for(lambda: self._next > index or wake_if(), timeout)

    def wake(self) -> None:
        """Wake waiting readers so they test their ``wake_if`` again (a dialogue change, shutdown)."""
        with self._cond:
            self._cond.notify_all()

    def clear(self) -> None:
        """Forget every frame (indices keep increasing, so old refs stay invalid)."""
        with self._cond:
            self._gen[:] = -1
            self._last_ts = -math.inf

    def __len__(self) -> int:
        return int((self._gen >= 0).sum())
