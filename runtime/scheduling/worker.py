"""The vision worker thread: new frames through the speculation as they arrive, yielding to turns.

It owns the pause protocol. A turn (or a neutral-face registration) enters ``paused()``: the
worker yields at once: between frames it stops, and inside a frame it parks at the detector's and
the encoder's next ``checkpoint`` (between P-Net scales, before R-Net and O-Net, between encoder
batches), keeping the vision lock and the frame's state, so the turn's graphs get both cores.
A turn that runs its text encoder and will fuse faces calls ``pause.encode_queued()``: the worker
first encodes the crops it has queued (the turn's faces) on its core beside the text encoder, then
parks, so the turn's tail after the text encoder is left with the frames the worker had not reached.
``pause.wait()`` lets a parked frame finish (nothing of it is lost or redone; an encoder batch it
still runs is split over both cores, the turn's thread being idle meanwhile), then takes the
vision lock (returning the ms waited) for the stages that touch the frame store; leaving the block
lets the worker go on. Under load (more than ``stride_backlog`` frames waiting) the worker
strides: stride = backlog // stride_backlog + 1, the next stride - 1 frames are marked strided
(counted, never used) and the one after them is processed.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable, Iterator, Optional

import numpy as np

from ugotme.runtime.frames.store import FrameStatus, FrameStore, Processed
from ugotme.runtime.frames.ring import FrameRef, FrameRing
from ugotme.runtime.vision.face_speculation import Speculation
from ugotme.runtime.turn.hints import HintBoard
from ugotme.runtime.vision.events import FrameVision, VisionListener

log = logging.getLogger(__name__)

__all__ = ["VisionWorker", "WorkerOptions", "Pause"]

NeutralLookup = Callable[[str], Optional[np.ndarray]]


@dataclass(frozen=True)
class WorkerOptions:
    """How the worker keeps up: striding (``stride`` "auto") and its encoding batch."""

    stride: str = "auto"
    stride_backlog: int = 8
    encode_batch: int = 4


class Pause:
    """A turn's hold on the worker (see the module docstring); ``wait`` takes the vision lock once."""

    def __init__(self, lock: threading.Lock, cores_free: threading.Event,
                 parked: Callable[[bool], Optional[bool]], wants_faces: threading.Event) -> None:
        self._lock = lock
        self._cores_free = cores_free
        self._parked = parked  # VisionWorker.quiet_for_turn
        self._wants_faces = wants_faces
        self.held = False
        self.quiet = False  # quiesce() found the worker parked: the store is read without the lock

    def encode_queued(self) -> None:
        """The turn runs its text encoder now and will fuse faces: the worker encodes the crops it
        has queued (the turn's faces) on its core meanwhile, then parks, instead of leaving them all
        to the turn's tail after the text encoder."""
        self._wants_faces.set()

    def wait(self) -> float:
        """Let a parked frame finish, then take the vision lock; returns the ms waited."""
        t0 = time.perf_counter()
        if not self.held:
            self._cores_free.set()  # a frame parked at a checkpoint goes on to its end
            self._lock.acquire()
            self.held = True
        return (time.perf_counter() - t0) * 1e3

    def quiesce(self, encoder: bool = False) -> float:
        """For reading the frame store only: the vision lock, or the worker parked at a checkpoint
        (it stays parked until the block ends, so nothing in the store changes and its frame in
        flight is finished after the turn). ``encoder``: the turn also encodes stored crops, so a
        worker parked inside a batch of encodings (whose buffers it holds) is let finish instead:
        ``wait()``. Returns the ms waited (until the worker's next checkpoint at most)."""
        t0 = time.perf_counter()
        while not self.held and not self.quiet:
            if self._lock.acquire(timeout=0.0005):
                self.held = True
                continue
            parked = self._parked(encoder)
            if parked is None:
                self.wait()
            elif parked:
                self.quiet = True
        return (time.perf_counter() - t0) * 1e3


class VisionWorker:
    """The worker thread over one ring, frame store and speculation (``start()`` runs it)."""

    def __init__(self, ring: FrameRing, store: FrameStore, speculation: Speculation, hints: HintBoard,
                 neutral_of: NeutralLookup, options: WorkerOptions = WorkerOptions()) -> None:
        self.ring = ring
        self.store = store
        self.speculation = speculation
        self.hints = hints
        self._neutral_of = neutral_of
        self.options = options
        self._lock = threading.Lock()  # held by whoever uses the store / speculation / detector
        self._no_turn = threading.Event()  # cleared while a turn (or registration) needs the cores
        self._no_turn.set()
        self._cores_free = threading.Event()  # cleared while a turn's graphs run: checkpoints park
        self._cores_free.set()
        self._ident: Optional[int] = None  # the worker thread's id: only it parks at checkpoints
        self.parks = 0  # frames parked mid-way for a turn (read without the lock: a plain int)
        self.parked = False  # the worker is parked at a checkpoint now
        self.parked_in_flush = False  # ... at the encoder's, inside a batch of encodings
        self._park_lock = threading.Lock()  # a park's state changes and a turn's reading of it
        self._wants_faces = threading.Event()  # set by Pause.encode_queued: flush before parking
        self._stream_reset = threading.Event()  # a turn ended: restart the speculation
        self._turn_near = threading.Event()  # a partial came: encode each crop at once until the turn
        self._stop = threading.Event()
        self._next = 0  # next ring index to process
        self._thread: Optional[threading.Thread] = None
        self._listeners: list[VisionListener] = []  # replaced, never mutated: read without the lock
        store.detector.checkpoint = self.checkpoint
        if store.encoder is not None:
            store.encoder.checkpoint = self._encoder_checkpoint
            store.encoder.hurry = self.turn_waits

    def checkpoint(self) -> None:
        """(The detector's checkpoint.) On the worker thread, while a turn holds the cores: park
        here, keeping the vision lock and the frame's state, until ``pause.wait()`` or the end of
        the turn. Other threads (a turn's own tail) pass straight through."""
        self._park(inside_flush=False)

    def _encoder_checkpoint(self) -> None:
        """(The encoder's checkpoint, inside a flush.) The same, except that when the turn asks for
        its queued crops (``encode_queued``) the flush in hand goes on: it is those crops. It never
        starts a second flush inside this one (that would reuse the batch buffer in hand)."""
        self._park(inside_flush=True)

    def _park(self, inside_flush: bool) -> None:
        if self._cores_free.is_set() or threading.get_ident() != self._ident:
            return
        if self._wants_faces.is_set():
            if inside_flush:
                return  # encoding the turn's queued crops: go on
            self._flush_for_turn()  # (lock held: the frame in flight is between detector stages)
        self.parks += 1
        with self._park_lock:
            self.parked_in_flush = inside_flush
            self.parked = True
        try:
            while not self._cores_free.wait(0.005):
                if self._stop.is_set():
                    return
                with self._park_lock:  # a turn that took the store quiet has cleared wants_faces
                    flush = self._wants_faces.is_set() and (inside_flush or self.speculation.pending > 0)
                    if flush:
                        self.parked = False
                if flush and inside_flush:
                    return  # the flush in hand is the turn's queued crops
                if flush:
                    self._flush_for_turn()
                    with self._park_lock:
                        self.parked = True
        finally:
            with self._park_lock:
                self.parked = False

    def quiet_for_turn(self, encoder: bool) -> Optional[bool]:
        """(Turn thread, ``Pause.quiesce``.) True: the worker is parked and stays so until the turn
        ends (no flush for the turn starts after this), so the store may be read without the lock
        (and, ``encoder``, crops encoded); False: not parked now; None: parked inside an encoder
        batch, whose buffers it holds: the turn must ``wait()`` for it."""
        with self._park_lock:
            if not self.parked:
                return False
            if encoder and self.parked_in_flush:
                return None
            self._wants_faces.clear()
            return True

    def turn_waits(self) -> bool:
        """(The encoder's hurry.) On the worker thread: a turn is blocked in ``pause.wait()`` on the
        work in hand, so its core is idle and the batch may be split over both."""
        return (not self._no_turn.is_set() and self._cores_free.is_set()
                and threading.get_ident() == self._ident)

    def _flush_for_turn(self) -> None:
        """(Worker thread, lock held.) Encode every queued crop while the turn's text encoder runs
        (its encoder checkpoints go on: ``inside_flush``)."""
        self._safe(self.speculation.flush)

    def add_listener(self, listener: VisionListener) -> None:
        """Call ``listener`` with a FrameVision after each frame the worker processes."""
        self._listeners = [*self._listeners, listener]

    def _tell(self, ref: FrameRef, done: Processed) -> None:
        """(Lock held.) Hand the frame's vision facts to the listeners; a failing one is dropped."""
        store = self.store
        ok = done.status == FrameStatus.OK
        vision = FrameVision(ref.seq, ref.timestamp, done.status.name, store.width(ref) if ok else 0,
                             store.height(ref) if ok else 0, tuple(store.faces(ref)) if ok else (),
                             done.pick, self.speculation.focus if ok else None)
        for listener in self._listeners:
            try:
                listener(vision)
            except Exception:
                log.exception("vision listener %r failed; it is removed", listener)
                self._listeners = [x for x in self._listeners if x is not listener]

    # --- the pause protocol ---------------------------------------------------------------
    @contextlib.contextmanager
    def paused(self) -> Iterator[Pause]:
        """Hold the worker for the block: it stops or parks at its next check; ``wait()`` takes the lock."""
        self._no_turn.clear()
        self._cores_free.clear()
        pause = Pause(self._lock, self._cores_free, self.quiet_for_turn, self._wants_faces)
        try:
            yield pause
        finally:
            self._wants_faces.clear()
            self._cores_free.set()
            if pause.held:
                self._lock.release()
            self._no_turn.set()

    def end_stream(self, end: float, now: bool = True) -> None:
        """(Paused.) A human turn ending at ``end`` was answered: restart the speculation and post
        the implicit hint for a follow-on utterance. ``now``: the lock is held, restart at once;
        else (the worker parked mid-frame, quiesce()) before its next frame, after the parked one."""
        self._turn_near.clear()
        if not now:
            self.hints.end_turn(end)
            self._stream_reset.set()
            return
        self._stream_reset.clear()
        self.speculation.reset()
        self.hints.end_turn(end)

    def expect_turn(self) -> None:
        """An interim transcript came: the turn is near, so each speaker crop is encoded as soon as
        its frame is processed (batches of one, a little dearer a face) and the turn finds at most
        the frame in flight left to do, not a batch."""
        self._turn_near.set()

    def request_stream_reset(self) -> None:
        """Restart the speculation before the next frame (robot turns, dialogue resets): no waiting."""
        self._stream_reset.set()

    # --- the thread ------------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="ugotme-vision", daemon=True)
        self._thread.start()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        self.ring.wake()
        if self._thread is not None:
            self._thread.join(timeout=timeout)

    def wait_idle(self, timeout: float = 10.0) -> bool:
        """Block until every frame pushed so far was processed (tests, offline runs)."""
        deadline = time.monotonic() + timeout
        while self.running:
            if self._next >= self.ring.next_index and not self.speculation.pending and not self.hints.unapplied:
                return True
            if time.monotonic() > deadline:
                return False
            time.sleep(0.005)
        return True

    def _loop(self) -> None:
        """Process new frames one at a time, re-reading the backlog after each so the stride adapts."""
        self._ident = threading.get_ident()
        while not self._stop.is_set():
            if not self._no_turn.is_set():
                if self._wants_faces.is_set() and self.speculation.pending and self._lock.acquire(blocking=False):
                    try:  # between frames when the turn began: its queued crops, then wait
                        self._flush_for_turn()
                    finally:
                        self._lock.release()
                    continue
                self._no_turn.wait(0.01 if self._wants_faces.is_set() else 0.1)
                continue
            refs, lost = self.ring.refs_since(self._next)
            with self._lock:
                if self._stream_reset.is_set():
                    self._stream_reset.clear()
                    self.speculation.reset()
                    self.hints.mark_unapplied()  # a pending hint for the next utterance survives
                hint = self.hints.take_unapplied()
                if hint is not None:
                    neutral = self._neutral_of(hint.person_id) if hint.person_id is not None else None
                    self._safe(self.speculation.begin_segment, hint.start, neutral, hint.person_id)
                if lost:
                    self.store.counters.frames_dropped += lost
                if not self._no_turn.is_set():
                    continue
                if self._step(refs):
                    continue
            self.ring.wait_for_push(self._next, timeout=0.1)

    def _step(self, refs: list) -> bool:
        """(Lock held.) One unit of work: a frame, or a batch of queued crops. False: idle."""
        opt = self.options
        todo = [r for r in refs if not self.store.has(r)]  # the turn's tail may have done some
        if refs and not todo:
            self._next = refs[-1].index + 1
        if not todo:
            if self.speculation.pending:
                self._safe(self.speculation.flush)
                return True
            return False
        stride = 1
        if opt.stride == "auto" and len(todo) > opt.stride_backlog:
            stride = len(todo) // opt.stride_backlog + 1
        for ref in todo[:stride - 1]:
            self.store.mark_strided(ref)
        ref = todo[stride - 1]
        try:
            done = self.speculation.process(ref)
        except Exception:
            log.exception("vision worker: process failed")
        else:
            if self._listeners:
                self._tell(ref, done)
        self._next = ref.index + 1
        # a turn waiting for the lock takes it now; the queued crops are encoded after the turn
        # (unless a turn ended meanwhile: the speculation restarts first, dropping them)
        batch = 1 if self._turn_near.is_set() else opt.encode_batch
        if self.speculation.pending >= batch and self._no_turn.is_set() and not self._stream_reset.is_set():
            self._safe(self.speculation.flush, batch)
        return True

    @staticmethod
    def _safe(fn: Callable, *args: object) -> None:
        try:
            fn(*args)
        except Exception:
            log.exception("vision worker: %s failed", getattr(fn, "__name__", fn))
