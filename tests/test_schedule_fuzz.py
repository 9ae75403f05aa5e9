"""Schedule fuzz: the engine driven from several threads with seeded random delays at every yield
point and lock boundary (the Engine's probe), over hundreds of interleavings of frames, partials,
utterance starts, human and robot turns and resets. Torch-free: a stub bundle whose detector finds
bright squares (tests/stubs/make_stub_bundle.py, ``bright_faces``), faces fused, exact mode.

Invariants of every run: it ends within its bound (no deadlock); every frame is accounted exactly
once; every answer equals the sequential no-worker answer within 1e-5; the counters agree with
each other and with what was sent; no engine thread logs an error. Two mutations show the fuzz
can fail: a dialogue context read without the lock, element by element (a torn read), and a
scheduler hand-off whose wake-up is dropped. ``UGOTME_FUZZ_RUNS`` raises the number of runs.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import random
import threading
import time
from dataclasses import dataclass, field

import cv2
import pytest

from stubs.make_stub_bundle import bright_face_frame, make_stub_bundle
from ugotme.runtime.bundle.loader import Bundle, open_bundle
from ugotme.runtime.engine import Engine, EngineOptions
from ugotme.runtime.scheduling.scheduler import Phase, Scheduler
from ugotme.runtime.turn.dialogue import DialogueState

W, H, SIDE, FPS = 160, 120, 24, 25.0
TEXTS = ["I can't believe it, that's amazing!", "Nobody told me about the party.", "Oh no, not again.",
         "What are you doing here?", "I love this place so much.", "Well, okay then."]
RUNS = int(os.environ.get("UGOTME_FUZZ_RUNS", "200"))
SCENARIOS = 4
HOLDS = ("never", "always", "auto")  # speculate_hold, by run: speculative runs beside the worker or parking it
BOUND_S = 20.0  # a run's wall-clock bound: beyond it the run is taken as deadlocked


@dataclass(frozen=True)
class Op:
    """One dialogue operation, in the order the dialogue thread performs it."""

    kind: str  # "human", "robot", "reset"
    text: str = ""
    utterance: int = -1  # index of the utterance whose frames a human turn's window holds


@dataclass
class Scenario:
    """Frames per utterance, the dialogue's operations, and the partials to send."""

    frames: list[list[tuple[bytes, float]]]  # per utterance: (jpeg, stamp), in push order
    ops: list[Op]
    partials: list[str]

    def window(self, k: int) -> tuple[float, float]:
        stamps = [t for _, t in self.frames[k]]
        return min(stamps) - 0.001, max(stamps) + 0.001


def make_scenario(seed: int) -> Scenario:
    rng = random.Random(seed)
    frames, ops, partials = [], [], []
    t, seq = 0.0, 0
    for k in range(3):
        n = rng.randint(4, 8)
        x0 = rng.randint(20, W - SIDE - 40)
        utt = []
        for i in range(n):
            x = x0 + 2 * i
            img = bright_face_frame(W, H, (x, 40, x + SIDE, 40 + SIDE), seed=seed * 100 + seq)
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
            assert ok
            utt.append((buf.tobytes(), round(t + i / FPS, 4)))
            seq += 1
        if rng.random() < 0.3:
            utt.reverse() if rng.random() < 0.5 else rng.shuffle(utt)  # late frames arrive out of order
        frames.append(utt)
        t += n / FPS + 0.5  # the next utterance starts well after this turn's end (no follow-on snap)
        if rng.random() < 0.35:
            ops.append(Op("robot", rng.choice(TEXTS)))
        if rng.random() < 0.2:
            ops.append(Op("reset"))
        text = rng.choice(TEXTS)
        ops.append(Op("human", text, k))
        partials += [text[:rng.randint(3, len(text))] for _ in range(rng.randint(0, 2))] + [text]
    return Scenario(frames, ops, partials)


def options(worker: bool) -> EngineOptions:
    return EngineOptions.of(seed=0, use_faces="always", focus_every=0, vision_stride="off", worker=worker,
                            verify_hashes=False, warm_up=False, encode_batch=2)


@pytest.fixture(scope="module")
def bright_bundle(tmp_path_factory: pytest.TempPathFactory) -> Bundle:
    out = make_stub_bundle(tmp_path_factory.mktemp("bright") / "b", bright_faces=True, max_frames=6)
    return open_bundle(out)


def fresh(bundle: Bundle) -> Bundle:
    """The same sessions in a Bundle an Engine may close (close() empties its sessions dict)."""
    return dataclasses.replace(bundle, sessions=dict(bundle.sessions))


def sequential_answers(bundle: Bundle, sc: Scenario) -> list:
    """The reference: no worker, no speculation, every operation in order on one thread."""
    with Engine(fresh(bundle), options(worker=False).replace(speculate=False)) as eng:
        out = []
        for op in sc.ops:
            if op.kind == "human":
                for seq_data, stamp in sc.frames[op.utterance]:
                    eng.push_frame(seq_data, stamp, 0)
                start, end = sc.window(op.utterance)
                out.append(eng.on_turn(op.text, start, end))
            elif op.kind == "robot":
                eng.on_turn(op.text, None, 0.0, from_robot=True, duration=0.0)
            else:
                eng.reset()
        return out


@dataclass
class RunReport:
    violations: list[str] = field(default_factory=list)
    held: int = 0  # speculative runs that held the cores


def run_schedule(bundle: Bundle, sc: Scenario, want: list, seed: int, bound_s: float = BOUND_S) -> RunReport:
    """One interleaving: frames, partials, hints and the dialogue on four threads, the probe
    sleeping a seeded random while at every yield point and lock boundary."""
    rng = random.Random(seed)
    rng_lock = threading.Lock()

    def probe(point: str) -> None:
        with rng_lock:
            pause = rng.random() * 0.002 if rng.random() < 0.4 else 0.0
        if pause:
            time.sleep(pause)

    report = RunReport()
    errors: list[BaseException] = []
    pushed = [threading.Event() for _ in sc.frames]
    dialogue_done = threading.Event()
    got: list = []
    eng = Engine(fresh(bundle), options(worker=True).replace(speculate_hold=HOLDS[seed % len(HOLDS)]), probe=probe)
    seq = iter(range(10 ** 6))

    def guarded(fn):
        def run() -> None:
            try:
                fn()
            except Exception as exc:  # noqa: BLE001 (any failure on a fuzz thread is a violation, reported below)
                errors.append(exc)
        return run

    def frames() -> None:
        for k, utt in enumerate(sc.frames):
            for data, stamp in utt:
                eng.push_frame(data, stamp, next(seq))
                probe("push")
            pushed[k].set()

    def dialogue() -> None:
        try:
            for op in sc.ops:
                probe("op")
                if op.kind == "human":
                    assert pushed[op.utterance].wait(bound_s)
                    start, end = sc.window(op.utterance)
                    got.append(eng.on_turn(op.text, start, end))
                elif op.kind == "robot":
                    eng.on_turn(op.text, None, 0.0, from_robot=True, duration=0.0)
                else:
                    eng.reset()
        finally:
            dialogue_done.set()

    partials_sent = [0]

    def partials() -> None:  # interim transcripts all along, as a streaming ASR sends them
        i = 0
        while not dialogue_done.is_set():
            probe("partial_thread")
            eng.on_partial(sc.partials[i % len(sc.partials)])
            partials_sent[0] += 1
            i += 1
            time.sleep(0.001)

    def hints() -> None:
        for k in range(len(sc.frames)):
            pushed[k].wait(bound_s)
            eng.begin_utterance(sc.window(k)[0])
            probe("hint_thread")

    def stats() -> None:
        last = 0
        while not dialogue_done.wait(0.003):
            s = eng.stats()
            if s.frames_decoded < last:
                report.violations.append(f"frames_decoded went back: {last} -> {s.frames_decoded}")
            last = s.frames_decoded

    threads = [threading.Thread(target=guarded(f), name=f"fuzz-{f.__name__}", daemon=True)
               for f in (frames, dialogue, partials, hints, stats)]
    t0 = time.monotonic()
    for th in threads:
        th.start()
    for th in threads:
        th.join(max(0.0, bound_s - (time.monotonic() - t0)))
    stuck = [th.name for th in threads if th.is_alive()]
    try:
        if stuck:
            report.violations.append(f"seed {seed}: threads still running after {bound_s} s: {stuck} "
                                     f"(scheduler phase {eng._parts.scheduler.phase.value})")
            return report
        if not eng.wait_idle(bound_s):
            report.violations.append(f"seed {seed}: the engine did not become idle")
        s = eng.stats()
        report.held = s.partials_held
    finally:
        eng.close()
        for th in threads:
            th.join(2.0)
    report.violations += [f"seed {seed}: {type(e).__name__}: {e}" for e in errors]
    n_frames = sum(len(u) for u in sc.frames)
    if (s.frames_decoded, s.frames_strided, s.frames_overwritten, s.decode_errors) != (n_frames, 0, 0, 0):
        report.violations.append(f"seed {seed}: frames pushed {n_frames}, decoded {s.frames_decoded}, strided "
                                 f"{s.frames_strided}, overwritten {s.frames_overwritten}, errors {s.decode_errors}")
    humans = sum(op.kind == "human" for op in sc.ops)
    robots = sum(op.kind == "robot" for op in sc.ops)
    if len(got) != len(want):
        report.violations.append(f"seed {seed}: {len(got)} answers, want {len(want)}")
    for k, (g, w) in enumerate(zip(got, want)):
        delta = max(abs(g.probabilities[lab] - p) for lab, p in w.probabilities.items())
        if delta > 1e-5 or g.face_frames != w.face_frames:
            report.violations.append(f"seed {seed}: turn {k}: probabilities off by {delta:.2e}, faces "
                                     f"{g.face_frames} vs {w.face_frames}")
    if (s.turns, s.robot_turns, s.turn_errors) != (humans + robots, robots, 0):
        report.violations.append(f"seed {seed}: turns {s.turns}/{s.robot_turns}/{s.turn_errors}, sent "
                                 f"{humans} human and {robots} robot")
    if s.faces_reused + s.faces_encoded_tail != sum(g.face_frames for g in got):
        report.violations.append(f"seed {seed}: faces reused {s.faces_reused} + encoded at turn end "
                                 f"{s.faces_encoded_tail} != faces used {sum(g.face_frames for g in got)}")
    sent = partials_sent[0]
    if s.partials_received != sent or s.partials_hit + s.partials_missed > humans:
        report.violations.append(f"seed {seed}: partials received {s.partials_received} of {sent}, hit "
                                 f"{s.partials_hit} + missed {s.partials_missed} > {humans} turns")
    if s.utterance_hints != len(sc.frames):
        report.violations.append(f"seed {seed}: {s.utterance_hints} hints counted, {len(sc.frames)} sent")
    return report


def fuzz(bundle: Bundle, runs: int, bound_s: float = BOUND_S, stop_at_first: bool = False) -> tuple[list[str], int]:
    """The violations of ``runs`` interleavings, and how many speculative runs held the cores."""
    violations: list[str] = []
    held = 0
    scenarios = [make_scenario(s) for s in range(SCENARIOS)]
    wants = [sequential_answers(bundle, sc) for sc in scenarios]
    for run in range(runs):
        sc_i = run % SCENARIOS
        report = run_schedule(bundle, scenarios[sc_i], wants[sc_i], seed=run, bound_s=bound_s)
        violations += report.violations
        held += report.held
        if violations and stop_at_first:
            break
    return violations, held


def _engine_errors(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [f"{r.name}: {r.getMessage()}" for r in caplog.records
            if r.levelno >= logging.ERROR and r.name.startswith("ugotme.")]


def test_the_reference_uses_faces(bright_bundle):
    """The scenarios exercise the face path: every human turn of the reference fuses faces."""
    for sc in (make_scenario(s) for s in range(SCENARIOS)):
        answers = sequential_answers(bright_bundle, sc)
        assert answers and all(a.face_frames >= 3 for a in answers)


def test_hundreds_of_interleavings_keep_every_invariant(bright_bundle, caplog):
    caplog.set_level(logging.ERROR)
    violations, held = fuzz(bright_bundle, RUNS)
    assert violations == [] and _engine_errors(caplog) == []
    assert held > 0  # speculative runs parked the worker in some interleavings


def test_the_fuzz_catches_a_torn_context_read(bright_bundle, caplog, monkeypatch):
    """A mutation: the dialogue context read without the lock, one turn at a time (as a read that
    is not atomic would be); the speculation thread then meets a context changing under it."""
    def torn_context(self: DialogueState) -> tuple:
        out = []
        for turn in self._context._turns:  # the live deque, no lock
            self._probe("context")
            out.append(turn)
        return tuple(out)

    monkeypatch.setattr(DialogueState, "context", torn_context)
    caplog.set_level(logging.ERROR)
    found: list[str] = []
    for _ in range(4):  # a few rounds of runs; the first violation ends it
        found = fuzz(bright_bundle, 20, stop_at_first=True)[0] + _engine_errors(caplog)
        if found:
            break
    assert found, "the torn context read went unnoticed"


def test_the_fuzz_catches_a_dropped_wake_up(bright_bundle, monkeypatch):
    """A mutation: the worker leaves its unit (handing the store to a waiting turn) without waking
    the turn; the turn then waits forever and the run exceeds its bound."""
    def leave_without_notify(self: Scheduler) -> None:
        with self._cond:
            if self._phase is Phase.WORKING:
                self._phase = Phase.IDLE
            elif self._phase in (Phase.YIELDING, Phase.FINISHING, Phase.FLUSHING):
                self._phase = Phase.TURN  # no notify_all: the waiting turn is never told

    monkeypatch.setattr(Scheduler, "leave", leave_without_notify)
    found = fuzz(bright_bundle, 30, bound_s=3.0, stop_at_first=True)[0]
    assert any("still running" in v or "did not become idle" in v for v in found), found
