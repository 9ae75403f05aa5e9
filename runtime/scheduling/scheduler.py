"""The hand-off between the vision worker and a turn: one state, one condition variable.

Two cores are shared by the vision worker (one thread, a unit of work at a time: a frame, or a
batch of queued crops) and a turn (its graphs run on both cores). A turn takes a ``TurnHold``
(``Scheduler.hold()``); the worker yields at once: between units it stops, inside a unit it
parks at its next yield point (the detector's and encoder's, given to them at construction),
keeping its unit's state. The turn then asks for what it needs from the frame store
(``TurnHold.store``): to read it quietly, to read it and encode stored crops, or to own it (the
parked unit finishes first). ``TurnHold.encode_queued`` has the worker encode the crops it has
queued on its own core while the turn's text encoder runs. A speculative text run may hold the
cores the same way (``try_hold``: only when nobody holds them; the turn runner first stops such a
run, so a turn never meets it). Every transition happens under the one
condition variable and wakes whoever waits on it; nobody polls. docs/ARCHITECTURE.md draws the
states.
"""

from __future__ import annotations

import contextlib
import enum
import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable, Iterator, Optional

from ugotme.runtime.scheduling.probe import Probe, no_probe

log = logging.getLogger(__name__)

__all__ = ["Access", "Phase", "Scheduler", "StoreGrant", "TurnHold", "Unit"]

class Phase(enum.Enum):
    """Where the worker and the turn stand (docs/ARCHITECTURE.md, "The scheduler")."""

    IDLE = "idle"  # no turn; the worker is between units (or waits for frames)
    WORKING = "working"  # no turn; the worker is inside a unit
    YIELDING = "yielding"  # a turn came while the worker was inside a unit: it parks at its next yield point
    PARKED = "parked"  # the worker waits at a detector yield point, its frame kept; the store is consistent
    PARKED_IN_BATCH = "parked_in_batch"  # ... at an encoder yield point, inside a batch whose buffers it holds
    FLUSHING = "flushing"  # the worker encodes its queued crops for the turn (from a park or between units)
    FINISHING = "finishing"  # the turn waits for the worker's unit to end (a batch then runs on both cores)
    TURN = "turn"  # the turn owns the store; the worker waits between units


class Access(enum.Enum):
    """What a turn needs of the frame store."""

    READ = "read"  # read only: a parked worker may stay parked (its frame is finished after the turn)
    READ_ENCODE = "read_encode"  # read, and encode stored crops: a worker parked inside a batch finishes it
    OWN = "own"  # process frames too (the tail): the worker's unit finishes first


class Unit(enum.Enum):
    """The unit of work the worker may start (``Scheduler.enter``)."""

    STREAM = "stream"  # no turn: a frame, or a batch of queued crops
    FLUSH_FOR_TURN = "flush_for_turn"  # a turn holds the cores and asked for the queued crops


@dataclass(frozen=True)
class StoreGrant:
    """A turn's access to the store: the ms it waited, and whether the worker stays parked mid-frame
    (its frame in flight is left out of this turn and finished after it)."""

    waited_ms: float
    worker_parked: bool


_HELD_BY_TURN = (Phase.YIELDING, Phase.PARKED, Phase.PARKED_IN_BATCH, Phase.FLUSHING, Phase.FINISHING, Phase.TURN)


class Scheduler:
    """Owns the worker/turn hand-off (see the module docstring). One worker, one turn at a time."""

    def __init__(self, probe: Probe = no_probe) -> None:
        self._cond = threading.Condition(threading.Lock())
        self._phase = Phase.IDLE
        self._flush_wanted = False  # the turn asked for the queued crops (encode_queued) and has not read the store
        self._stopped = False
        self._worker: Optional[int] = None  # the worker thread's id: only it parks
        self._flush: Callable[[], object] = lambda: None  # the worker's "encode the queued crops"
        self._probe = probe
        self.parks = 0  # units parked mid-way for a turn (an int read without the lock)

    @property
    def phase(self) -> Phase:
        return self._phase

    # --- the worker's side ------------------------------------------------------------------
    def attach_worker(self, flush_queued: Callable[[], object]) -> None:
        """(Worker thread, at its start.) This thread parks at yield points; ``flush_queued`` encodes
        its queued crops when a parked turn asks for them."""
        with self._cond:
            self._worker = threading.get_ident()
            self._flush = flush_queued

    def enter(self) -> Optional[Unit]:
        """(Worker.) Wait until a unit may start: no turn (STREAM), or a turn that asked for the
        queued crops (FLUSH_FOR_TURN). None: stopped. End every unit with ``leave``."""
        self._probe("enter")
        with self._cond:
            while True:
                if self._stopped:
                    return None
                if self._phase is Phase.IDLE:
                    self._set(Phase.WORKING)
                    return Unit.STREAM
                if self._phase is Phase.TURN and self._flush_wanted:
                    self._flush_wanted = False
                    self._set(Phase.FLUSHING)
                    return Unit.FLUSH_FOR_TURN
                self._cond.wait()

    def leave(self) -> None:
        """(Worker.) The unit ended: a turn that waited for it owns the store now."""
        self._probe("leave")
        with self._cond:
            if self._phase is Phase.WORKING:
                self._set(Phase.IDLE)
            elif self._phase in (Phase.YIELDING, Phase.FINISHING, Phase.FLUSHING):
                self._set(Phase.TURN)

    def pause_here(self, in_encode: bool) -> None:
        """(The detector's and encoder's yield point.) On the worker thread while a turn holds the
        cores: park here, keeping the unit's state, until the turn lets the unit finish or ends.
        Other threads (a turn's own tail, a neutral-face registration) pass straight through."""
        if threading.get_ident() != self._worker:
            return
        self._probe("yield_in_encode" if in_encode else "yield")
        if self._phase is Phase.WORKING:
            return  # the common case, decided without the lock: a turn that starts now parks it next time
        with self._cond:
            while True:
                phase = self._phase
                if self._stopped or phase in (Phase.WORKING, Phase.FINISHING, Phase.FLUSHING):
                    return  # FLUSHING: this batch is the turn's queued crops
                if phase is Phase.YIELDING:
                    if in_encode and self._flush_wanted:
                        return  # the batch in hand is the turn's queued crops
                    if not in_encode and self._flush_wanted:
                        self._flush_for_turn()  # then park
                        continue
                    self.parks += 1
                    self._set(Phase.PARKED_IN_BATCH if in_encode else Phase.PARKED)
                    continue
                if phase is Phase.PARKED_IN_BATCH and self._flush_wanted:
                    self._set(Phase.YIELDING)  # the batch in hand is the turn's queued crops
                    return
                if phase is Phase.PARKED and self._flush_wanted:
                    self._flush_for_turn()
                    continue
                self._cond.wait()

    def _flush_for_turn(self) -> None:
        """(Worker at a detector yield point, lock held.) Encode the queued crops now, beside the
        turn's text encoder; the caller then parks (or goes on, when the turn ended meanwhile)."""
        self._flush_wanted = False
        self._set(Phase.FLUSHING)
        self._cond.release()
        try:
            self._probe("flush")
            self._flush()
        except Exception:
            log.exception("vision worker: encoding the queued crops for a turn failed")
        finally:
            self._cond.acquire()
        if self._phase is Phase.FLUSHING:
            self.parks += 1
            self._set(Phase.PARKED)

    def hurried(self) -> bool:
        """(The encoder.) The worker's batch is what a turn waits for: split it over both cores."""
        return self._phase is Phase.FINISHING and threading.get_ident() == self._worker

    def stop(self) -> None:
        """Wake and release the worker for good (Engine.close)."""
        with self._cond:
            self._stopped = True
            self._cond.notify_all()

    # --- the turn's side ---------------------------------------------------------------------
    @contextlib.contextmanager
    def hold(self) -> Iterator["TurnHold"]:
        """Hold the cores for a turn (or a neutral-face registration): the worker stops or parks at
        its next yield point; leaving the block lets it go on. Raises when already held."""
        if not self._acquire():
            raise RuntimeError("the scheduler is already held by a turn")
        try:
            yield TurnHold(self)
        finally:
            self._release()

    @contextlib.contextmanager
    def try_hold(self) -> Iterator[bool]:
        """Hold the cores when nobody does (a speculative text run on both cores); never waits.
        Yields whether it holds them."""
        held = self._acquire()
        try:
            yield held
        finally:
            if held:
                self._release()

    def _acquire(self) -> bool:
        self._probe("hold")
        with self._cond:
            if self._phase in _HELD_BY_TURN:
                return False
            self._set(Phase.TURN if self._phase is Phase.IDLE else Phase.YIELDING)
        return True

    def _release(self) -> None:
        self._probe("release")
        with self._cond:
            self._flush_wanted = False
            # TURN: the worker waits between units; else it is inside a unit, which goes on
            self._set(Phase.IDLE if self._phase is Phase.TURN else Phase.WORKING)

    def _encode_queued(self) -> None:
        self._probe("encode_queued")
        with self._cond:
            if self._phase in _HELD_BY_TURN:
                self._flush_wanted = True
                self._cond.notify_all()

    def _store(self, access: Access) -> StoreGrant:
        t0 = time.perf_counter()
        self._probe("store")
        with self._cond:
            while True:
                phase = self._phase
                if self._stopped:
                    raise RuntimeError("the scheduler was stopped (the engine is closing)")
                if phase is Phase.TURN:
                    break
                if phase is Phase.PARKED and access is not Access.OWN:
                    break
                if phase is Phase.PARKED_IN_BATCH and access is Access.READ:
                    break
                if phase in (Phase.PARKED, Phase.PARKED_IN_BATCH):
                    self._set(Phase.FINISHING)  # the parked unit goes on to its end
                self._cond.wait()
            self._flush_wanted = False  # no flush for the turn starts once it reads the store
            parked = self._phase is not Phase.TURN
        return StoreGrant((time.perf_counter() - t0) * 1e3, parked)

    def _set(self, phase: Phase) -> None:
        """(Lock held.) Move to ``phase`` and wake every waiter (each re-checks its own condition)."""
        if phase is not self._phase:
            log.debug("scheduler: %s -> %s", self._phase.value, phase.value)
            self._phase = phase
            self._cond.notify_all()


class TurnHold:
    """A turn's hold on the cores (``Scheduler.hold``): what it may ask of the worker."""

    def __init__(self, scheduler: Scheduler) -> None:
        self._scheduler = scheduler

    def encode_queued(self) -> None:
        """The turn runs its text encoder now and will fuse faces: the worker encodes the crops it
        has queued (the turn's faces) on its core meanwhile, then parks."""
        self._scheduler._encode_queued()

    def store(self, access: Access) -> StoreGrant:
        """Wait until the store may be used as ``access`` says (see Access); a second call may
        widen the access (READ_ENCODE, then OWN)."""
        return self._scheduler._store(access)
