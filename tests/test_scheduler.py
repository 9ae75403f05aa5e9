"""The scheduler's hand-off between a worker thread and a turn, state by state (no bundle, no torch):
a stand-in worker thread steps through units and yield points as the vision worker does."""

from __future__ import annotations

import re
import threading
import time
from pathlib import Path
from typing import Callable

import pytest

from ugotme.runtime.scheduling.scheduler import Access, Phase, Scheduler, Unit

ARCHITECTURE = Path(__file__).resolve().parents[1] / "docs" / "ARCHITECTURE.md"


class Worker:
    """A thread running ``script(scheduler, log)`` as the vision worker would, logging what it did."""

    def __init__(self, sched: Scheduler, script: Callable[[Scheduler, list], None],
                 flush: Callable[[], object] = lambda: 0) -> None:
        self.log: list = []
        self.sched = sched
        self._thread = threading.Thread(target=self._run, args=(script, flush), daemon=True)

    def _run(self, script, flush) -> None:
        self.sched.attach_worker(flush)
        script(self.sched, self.log)

    def start(self) -> "Worker":
        self._thread.start()
        return self

    def join(self) -> None:
        self._thread.join(10)
        assert not self._thread.is_alive()


def wait_for(predicate: Callable[[], bool], timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.001)


def test_a_turn_between_units_owns_the_store_at_once():
    sched = Scheduler()
    with sched.hold() as hold:
        assert sched.phase is Phase.TURN
        grant = hold.store(Access.OWN)
        assert not grant.worker_parked
    assert sched.phase is Phase.IDLE
    with pytest.raises(RuntimeError):  # one turn at a time
        with sched.hold(), sched.hold():
            pass


def test_the_worker_parks_at_its_next_yield_point_and_its_unit_finishes_later():
    sched = Scheduler()
    in_unit, go = threading.Event(), threading.Event()

    def script(s: Scheduler, log: list) -> None:
        assert s.enter() is Unit.STREAM
        in_unit.set()
        go.wait(10)
        s.pause_here(in_encode=False)  # parks: the turn holds the cores
        log.append(("resumed", s.phase))
        s.leave()
        log.append(("left", s.phase))

    w = Worker(sched, script).start()
    assert in_unit.wait(10)
    with sched.hold() as hold:
        assert sched.phase is Phase.YIELDING
        go.set()
        wait_for(lambda: sched.phase is Phase.PARKED)
        grant = hold.store(Access.READ)  # a parked worker may stay parked for a read
        assert grant.worker_parked and sched.phase is Phase.PARKED
        grant = hold.store(Access.OWN)  # the parked unit finishes first
        assert not grant.worker_parked and sched.phase is Phase.TURN
    w.join()
    assert w.log == [("resumed", Phase.FINISHING), ("left", Phase.TURN)]
    assert sched.phase is Phase.IDLE and sched.parks == 1


def test_a_worker_parked_inside_a_batch_finishes_it_for_a_turn_that_encodes_split_over_both_cores():
    sched = Scheduler()
    in_unit, go = threading.Event(), threading.Event()

    def script(s: Scheduler, log: list) -> None:
        s.enter()
        in_unit.set()
        go.wait(10)
        s.pause_here(in_encode=True)
        log.append(("hurried", s.hurried()))
        s.leave()

    w = Worker(sched, script).start()
    assert in_unit.wait(10)
    with sched.hold() as hold:
        go.set()
        wait_for(lambda: sched.phase is Phase.PARKED_IN_BATCH)
        assert hold.store(Access.READ).worker_parked  # reading does not need the batch's buffers
        assert not hold.store(Access.READ_ENCODE).worker_parked  # encoding does: the batch finishes
        assert not sched.hurried()  # only the worker's own batch is split
    w.join()
    assert w.log == [("hurried", True)]


def test_queued_crops_are_encoded_for_the_turn_from_a_parked_frame_and_between_units():
    sched = Scheduler()
    flushed: list = []
    in_unit, go = threading.Event(), threading.Event()

    def flush() -> int:
        flushed.append((threading.current_thread().name, sched.phase))
        sched.pause_here(in_encode=True)  # the encoder's own yield point inside the flush: goes on
        return 1

    def script(s: Scheduler, log: list) -> None:
        s.enter()
        in_unit.set()
        go.wait(10)
        s.pause_here(in_encode=False)
        s.leave()
        log.append(s.enter())  # a second turn, between units: a unit of its own
        flush()
        s.leave()

    w = Worker(sched, script, flush).start()
    w._thread.name = "worker"
    assert in_unit.wait(10)
    with sched.hold() as hold:
        go.set()
        wait_for(lambda: sched.phase is Phase.PARKED)
        hold.encode_queued()
        wait_for(lambda: len(flushed) == 1 and sched.phase is Phase.PARKED)
        hold.store(Access.OWN)
    assert flushed == [("worker", Phase.FLUSHING)]
    wait_for(lambda: sched.phase is Phase.IDLE)
    with sched.hold() as hold:
        hold.encode_queued()
        wait_for(lambda: len(flushed) == 2)
        grant = hold.store(Access.READ)  # waits for the flush unit to end
        assert not grant.worker_parked and sched.phase is Phase.TURN
    w.join()
    assert w.log == [Unit.FLUSH_FOR_TURN] and flushed[1] == ("worker", Phase.FLUSHING)


def test_the_turn_reading_the_store_withdraws_its_request_for_queued_crops():
    sched = Scheduler()
    with sched.hold() as hold:
        hold.encode_queued()
        hold.store(Access.READ)
        assert not sched._flush_wanted  # no flush starts once the turn reads the store


def test_stop_releases_a_parked_worker_and_the_turn_asking_for_the_store_then_raises():
    sched = Scheduler()
    in_unit = threading.Event()

    def script(s: Scheduler, log: list) -> None:
        s.enter()
        in_unit.set()
        wait_for(lambda: s.phase is Phase.YIELDING)
        s.pause_here(in_encode=False)
        log.append("released")
        assert s.enter() is None

    w = Worker(sched, script).start()
    assert in_unit.wait(10)
    with sched.hold() as hold:
        wait_for(lambda: sched.phase is Phase.PARKED)
        sched.stop()
        w.join()
        with pytest.raises(RuntimeError):
            hold.store(Access.OWN)
    assert w.log == ["released"]


def test_other_threads_pass_yield_points_straight_through():
    sched = Scheduler()
    sched.attach_worker(lambda: 0)  # this thread is the worker
    done: list = []
    with sched.hold():
        t = threading.Thread(target=lambda: (sched.pause_here(False), done.append(True)))
        t.start()
        t.join(10)
    assert done == [True]


def test_every_phase_is_drawn_in_the_architecture_doc():
    """docs/ARCHITECTURE.md, "The scheduler": one row per state, named as in the code."""
    text = ARCHITECTURE.read_text()
    section = text[text.index("## The scheduler"):]
    section = section[:section.index("\n## ", 3)] if "\n## " in section[3:] else section
    drawn = set(re.findall(r"`([A-Z_]+)`", section))
    assert {p.name for p in Phase} <= drawn
