"""The vision worker thread: new frames through the face speculation as they arrive.

Each unit of work (a frame, or a batch of queued crops) runs between ``Scheduler.enter`` and
``Scheduler.leave``; inside a unit the detector and the encoder yield to a turn at their yield
points (the scheduler parks the worker there). Before each unit the worker brings its speculation
up to date with the dialogue (``DialogueView``): a new epoch (a turn ended, a reset) restarts it,
a new hint re-anchors it. Under load (more than ``stride_backlog`` frames waiting) the worker
strides: stride = backlog // stride_backlog + 1, the next stride - 1 frames are marked strided
(counted, never used) and the one after them is processed.
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass
from typing import Callable, Optional

from ugotme.runtime.frames.ring import FrameRef, FrameRing
from ugotme.runtime.frames.store import FrameStatus, FrameStore, Processed
from ugotme.runtime.scheduling.probe import Probe, no_probe
from ugotme.runtime.scheduling.scheduler import Phase, Scheduler, Unit
from ugotme.runtime.turn.dialogue import DialogueState
from ugotme.runtime.vision.events import FrameVision, VisionListener
from ugotme.runtime.vision.face_speculation import FaceSpeculation

log = logging.getLogger(__name__)

__all__ = ["VisionWorker", "WorkerOptions"]


@dataclass(frozen=True)
class WorkerOptions:
    """How the worker keeps up: striding (``stride`` "auto") and its encoding batch."""

    stride: str = "auto"
    stride_backlog: int = 8
    encode_batch: int = 4


class VisionWorker:
    """The worker thread over one ring, frame store and face speculation (``start()`` runs it)."""

    def __init__(self, ring: FrameRing, store: FrameStore, speculation: FaceSpeculation, dialogue: DialogueState,
                 scheduler: Scheduler, options: WorkerOptions = WorkerOptions(), probe: Probe = no_probe) -> None:
        self._ring = ring
        self._store = store
        self._spec = speculation
        self._dialogue = dialogue
        self._scheduler = scheduler
        self._options = options
        self._probe = probe
        self._stop = False
        self._next = 0  # next ring index to process
        self._seen_version = -1  # the dialogue version the speculation was brought up to date with
        self._seen_epoch = 0
        self._applied_hint: Optional[object] = None  # the hint the speculation was anchored on
        self._turn_near = False
        self._idle = threading.Condition()  # notified after every unit (wait_idle)
        self._thread: Optional[threading.Thread] = None
        self._listeners: list[VisionListener] = []  # replaced, never mutated: read without a lock

    def add_listener(self, listener: VisionListener) -> None:
        """Call ``listener`` with a FrameVision after each frame the worker processes."""
        self._listeners = [*self._listeners, listener]

    # --- the thread ------------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="ugotme-vision", daemon=True)
        self._thread.start()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def stop(self, timeout: float = 5.0) -> None:
        self._stop = True
        self._scheduler.stop()
        self._ring.wake()
        if self._thread is not None:
            self._thread.join(timeout=timeout)

    def wait_idle(self, timeout: float = 10.0) -> bool:
        """Block until every frame pushed so far was processed, no crop is queued and the
        speculation follows the latest dialogue change (tests, offline runs)."""
        with self._idle:
            return self._idle.wait_for(lambda: not self.running or self._caught_up(), timeout)

    def hold_budget_ms(self) -> float:
        """How long the cores may be held from now before more frames wait than ``stride_backlog``
        (the worker would then stride): inf when it never strides or no frames stream."""
        interval = self._ring.mean_interval()
        if self._options.stride != "auto" or interval is None or interval <= 0:
            return math.inf
        waiting = self._ring.next_index - self._next  # ints read without a lock (any thread)
        return max(0.0, (self._options.stride_backlog - waiting) * interval * 1e3)

    def _caught_up(self) -> bool:
        return (self._next >= self._ring.next_index and not self._spec.pending
                and self._seen_version == self._dialogue.version)

    def _loop(self) -> None:
        """One unit at a time; between units it waits for frames (or a dialogue change)."""
        self._scheduler.attach_worker(self._flush_all)
        while not self._stop:
            unit = self._scheduler.enter()
            if unit is None:
                break
            try:
                worked = self._flush_all() > 0 if unit is Unit.FLUSH_FOR_TURN else self._stream_unit()
            finally:
                self._scheduler.leave()
            with self._idle:
                self._idle.notify_all()
            if unit is Unit.STREAM and not worked:
                self._ring.wait_for_push(self._next, timeout=1.0, wake_if=self._woken)
        with self._idle:
            self._idle.notify_all()

    def _woken(self) -> bool:
        """(Under the ring's lock, while idle.) Something besides a frame needs the worker."""
        return self._stop or self._dialogue.version != self._seen_version

    def _stream_unit(self) -> bool:
        """One unit with no turn: follow the dialogue, then a frame or a batch of queued crops.
        False: nothing to do."""
        self._follow_dialogue()
        refs, lost = self._ring.refs_since(self._next)
        if lost:
            self._store.count_overwritten(lost)
        return self._step(refs)

    def _follow_dialogue(self) -> None:
        """Restart the speculation on a new epoch; re-anchor it on a new hint."""
        if self._dialogue.version == self._seen_version:
            return
        view = self._dialogue.view()
        if view.epoch != self._seen_epoch:
            self._spec.reset()
            self._seen_epoch = view.epoch
            self._applied_hint = None  # the current hint applies again to the new speculation
        if view.hint is not None and view.hint is not self._applied_hint:
            self._applied_hint = view.hint
            self._safe(self._spec.begin_segment, view.hint.start, view.hint_neutral, view.hint.person_id)
        self._turn_near = view.turn_near
        self._seen_version = view.version

    def _step(self, refs: list[FrameRef]) -> bool:
        """A frame, or a batch of queued crops. False: idle."""
        opt = self._options
        store = self._store
        todo = [r for r in refs if not store.has(r)]  # a turn's tail may have done some
        if refs and not todo:
            self._next = refs[-1].index + 1
        if not todo:
            if self._spec.pending:
                self._flush_all()
                return True
            return False
        stride = 1
        if opt.stride == "auto" and len(todo) > opt.stride_backlog:
            stride = len(todo) // opt.stride_backlog + 1
        for ref in todo[:stride - 1]:
            store.mark_strided(ref)
        ref = todo[stride - 1]
        self._probe("frame")
        try:
            done = self._spec.process(ref)
        except Exception:
            log.exception("vision worker: process failed")
        else:
            if self._listeners:
                self._tell(ref, done)
        self._next = ref.index + 1
        # a partial came: each crop is encoded as it comes (the turn finds at most one left)
        # (not when a turn came during the frame: it takes the store first; nor when the dialogue
        # moved: a new epoch drops the queue)
        batch = 1 if self._turn_near else opt.encode_batch
        if (self._spec.pending >= batch and self._scheduler.phase is Phase.WORKING
                and self._dialogue.version == self._seen_version):
            self._safe(self._spec.flush, batch)
        return True

    def _flush_all(self) -> int:
        """Encode every queued crop (a unit of its own, or a turn's request from a parked frame)."""
        try:
            return self._spec.flush()
        except Exception:
            log.exception("vision worker: encoding the queued crops failed")
            return 0

    def _tell(self, ref: FrameRef, done: Processed) -> None:
        """Hand the frame's vision facts to the listeners; a failing one is dropped."""
        store = self._store
        ok = done.status == FrameStatus.OK
        vision = FrameVision(ref.seq, ref.timestamp, done.status.name, store.width(ref) if ok else 0,
                             store.height(ref) if ok else 0, tuple(store.faces(ref)) if ok else (),
                             done.pick, self._spec.focus if ok else None)
        for listener in self._listeners:
            try:
                listener(vision)
            except Exception:
                log.exception("vision listener %r failed; it is removed", listener)
                self._listeners = [x for x in self._listeners if x is not listener]

    @staticmethod
    def _safe(fn: Callable, *args: object) -> None:
        try:
            fn(*args)
        except Exception:
            log.exception("vision worker: %s failed", getattr(fn, "__name__", fn))
