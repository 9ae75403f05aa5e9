"""Speculative turns on interim transcripts (Engine.on_partial): a turn whose final prompt equals
the last encoded partial's reuses it and answers exactly as the cold path; a wrong partial, or a
context that changed since, gives exactly the cold answer; counters and the note say what happened.
Real engines: the default bundle (real MiniLM, MTCNN, face encoder) and the stub bundle."""

from __future__ import annotations

import contextlib
import math
import time

import cv2
import numpy as np
import pytest

from ugotme.runtime.engine import Engine, EngineOptions
from ugotme.runtime.frames.ring import FrameRing
from ugotme.runtime.errors import TurnError
from ugotme.runtime.notes import NoteCode
from ugotme.runtime.scheduling.scheduler import Scheduler
from ugotme.runtime.scheduling.worker import VisionWorker, WorkerOptions
from ugotme.runtime.text.speculation import Pace, TextSpeculator
from vision_scenes import speaker_scene

FPS = 25.0
FINAL = "I can't believe it, that's amazing!"


def _codes(result) -> list[NoteCode]:
    return [n.code for n in result.notes]


@pytest.fixture(scope="module")
def scene_jpegs() -> list[bytes]:
    img, _ = speaker_scene()
    small = cv2.cvtColor(cv2.resize(img, (640, 360), interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2BGR)
    out = []
    for i in range(5):
        ok, buf = cv2.imencode(".jpg", np.roll(small, 3 * i, axis=1))
        assert ok
        out.append(buf.tobytes())
    return out


def _dialogue(bundle, partials: list[list[str]], finals: list[str], frames: list[bytes], **kw):
    """Turns ``finals`` (each after its ``partials``), frames streamed before each; results + stats."""
    with Engine.from_bundle(bundle, EngineOptions.of(seed=0, focus_every=0, vision_stride="off", **kw)) as eng:
        out = []
        t = 0.0
        for k, (parts, final) in enumerate(zip(partials, finals)):
            start = t
            for i, data in enumerate(frames):
                eng.push_frame(data, t, k * 100 + i)
                t += 1 / FPS
            for text in parts:
                eng.on_partial(text)
                assert eng.wait_idle(60)
            out.append(eng.on_turn(final, start, t))
            t += 0.1
        return out, eng.stats()


@pytest.mark.parametrize("use_faces,hold", [("always", "always"), ("auto", "never")])
def test_matching_partial_is_reused_and_answers_as_the_cold_path(default_bundle, scene_jpegs, use_faces, hold):
    """Whether the speculative runs park the worker (hold "always") or run beside it, a hit answers
    as the cold path."""
    finals = [FINAL, "What do we do now?"]
    partials = [["I can't", "I can't believe it, that's", FINAL], ["What do", "What do we do now?"]]
    cold, cs = _dialogue(default_bundle, [[], []], finals, scene_jpegs, use_faces=use_faces)
    hot, hs = _dialogue(default_bundle, partials, finals, scene_jpegs, use_faces=use_faces, speculate_hold=hold)
    for c, h in zip(cold, hot):
        assert NoteCode.SPECULATIVE_TEXT in _codes(h) and NoteCode.SPECULATIVE_TEXT not in _codes(c)
        assert h.face_frames == c.face_frames and h.emotion == c.emotion
        for lab, p in c.probabilities.items():
            assert h.probabilities[lab] == pytest.approx(p, abs=1e-5)
    assert (hs.partials_received, hs.partials_hit, hs.partials_missed) == (5, 2, 0)
    assert hs.partials_encoded == 5  # each waited for: none superseded
    assert hs.partials_held == (5 if hold == "always" else 0)
    assert (cs.partials_received, cs.partials_hit, cs.partials_missed) == (0, 0, 0)


def test_wrong_partial_or_changed_context_gives_exactly_the_cold_answer(default_bundle, scene_jpegs):
    finals = [FINAL, "What do we do now?"]
    cold, _ = _dialogue(default_bundle, [[], []], finals, scene_jpegs, use_faces="always")
    wrong, ws = _dialogue(default_bundle, [["I can't believe it"], ["What do we do"]], finals, scene_jpegs,
                          use_faces="always")
    for c, w in zip(cold, wrong):
        assert NoteCode.SPECULATIVE_TEXT not in _codes(w)
        assert w.probabilities == c.probabilities  # the cold path ran: bit for bit the same
    assert (ws.partials_hit, ws.partials_missed, ws.partials_encoded) == (0, 2, 2)

    # the same text, but a robot turn changed the context after the partial was encoded
    with Engine.from_bundle(default_bundle, EngineOptions.of(seed=0)) as eng:
        eng.on_partial(FINAL)
        assert eng.wait_idle(60)
        eng.on_turn("Really?", None, 0.5, duration=0.0, from_robot=True)
        r = eng.on_turn(FINAL, None, 1.0, duration=0.0)
        s = eng.stats()
    assert NoteCode.SPECULATIVE_TEXT not in _codes(r) and (s.partials_hit, s.partials_missed) == (0, 1)


def test_newest_partial_wins_and_a_mismatching_run_is_cancelled(default_bundle):
    """A newer partial cancels the run in flight for an older one (its session stops) and is
    encoded next; a run in flight for another prompt is cancelled at turn end, and the turn is
    answered cold."""
    with Engine.from_bundle(default_bundle, EngineOptions.of(seed=0)) as want_eng:
        want = want_eng.on_turn(FINAL, None, 1.0, duration=0.0)
    with Engine.from_bundle(default_bundle, EngineOptions.of(seed=0)) as eng:
        spec = eng._parts.text_speculator
        runs: list[str] = []
        stopped: list[str] = []
        real = spec._make_sessions
        tokenizer = eng._parts.models.tokenizer

        class Blocking:  # a text encoder whose run lasts until it is terminated
            def encode(self, ids, mask, run_options=None):
                text = tokenizer._tk.decode(ids[0].tolist())
                runs.append(text)
                until = time.monotonic() + 30
                while not run_options.terminate and time.monotonic() < until:
                    time.sleep(0.001)
                stopped.append(text)
                raise RuntimeError("terminated")

        def sessions():
            made = real()
            return type(made)(Blocking(), made.fusion)

        spec._make_sessions = sessions

        def wait_for(cond) -> None:
            until = time.monotonic() + 60
            while not cond() and time.monotonic() < until:
                time.sleep(0.005)
            assert cond()

        eng.on_partial("I can't")
        wait_for(lambda: len(runs) == 1)
        eng.on_partial("I can't")  # the same hypothesis again: its run goes on
        eng.on_partial("I can't believe it")  # cancels the run for the older partial
        wait_for(lambda: len(runs) == 2 and len(stopped) == 1)
        assert "believe" in runs[1] and "believe" not in stopped[0]
        r = eng.on_turn(FINAL, None, 1.0, duration=0.0)  # cancels the run for "I can't believe it"
        s = eng.stats()
    assert len(stopped) == 2
    assert NoteCode.SPECULATIVE_TEXT not in _codes(r) and r.probabilities == want.probabilities
    assert (s.partials_received, s.partials_superseded, s.partials_cancelled) == (3, 1, 1)
    assert (s.partials_hit, s.partials_missed, s.partials_encoded) == (0, 1, 0)


def test_a_matching_run_expected_to_end_later_than_a_cold_one_is_cancelled(default_bundle):
    """The run in flight is for the final prompt, but (by the running means) it would end later
    than the turn path's own run on both cores: it is cancelled and the turn goes cold."""
    with Engine.from_bundle(default_bundle, EngineOptions.of(seed=0)) as want_eng:
        want = want_eng.on_turn(FINAL, None, 1.0, duration=0.0)
    with Engine.from_bundle(default_bundle, EngineOptions.of(seed=0)) as eng:
        spec = eng._parts.text_speculator
        started: list[bool] = []
        real = spec._make_sessions

        class Slow:
            def encode(self, ids, mask, run_options=None):
                started.append(True)
                until = time.monotonic() + 30
                while not run_options.terminate and time.monotonic() < until:
                    time.sleep(0.001)
                raise RuntimeError("terminated")

        spec._make_sessions = lambda: type(real())(Slow(), None)
        # runs beside the worker at 100 ms a token against 0.01 ms on the turn path
        spec._pace = Pace(beside_ms_per_token=100.0, cold_ms_per_token=0.01)
        eng.on_partial(FINAL)
        until = time.monotonic() + 60
        while not started and time.monotonic() < until:
            time.sleep(0.005)
        r = eng.on_turn(FINAL, None, 1.0, duration=0.0)
        s = eng.stats()
    assert NoteCode.SPECULATIVE_TEXT not in _codes(r) and r.probabilities == want.probabilities
    assert (s.partials_cancelled, s.partials_hit, s.partials_missed) == (1, 0, 1)


def test_bad_partials_are_refused_and_off_means_off(stub_bundle):
    with Engine.from_bundle(stub_bundle, EngineOptions.of(seed=0)) as eng:
        with pytest.raises(TurnError):
            eng.on_partial("")
        with pytest.raises(TurnError):
            eng.on_partial("bad\x00text")
        assert eng.stats().partials_received == 0
    with Engine.from_bundle(stub_bundle, EngineOptions.of(seed=0, speculate=False)) as eng:
        eng.on_partial("hello")
        r = eng.on_turn("hello", None, 1.0, duration=0.0)
        assert NoteCode.SPECULATIVE_TEXT not in _codes(r) and eng.stats().partials_received == 0


@pytest.fixture(scope="module")
def stub_bundle(tmp_path_factory):
    pytest.importorskip("onnx")
    from stubs.make_stub_bundle import make_stub_bundle

    return make_stub_bundle(tmp_path_factory.mktemp("stub"))


def test_a_run_told_to_stop_that_ends_anyway_is_dropped_and_counted_once(default_bundle):
    """A newer partial arrives while the run for the older one is on its last operator: the run
    returns normally although told to stop. It is dropped (counted superseded once, never also
    encoded), and the newer partial is encoded."""
    with Engine.from_bundle(default_bundle, EngineOptions.of(seed=0)) as eng:
        spec = eng._parts.text_speculator
        real = spec._make_sessions
        newer_sent: list[bool] = []

        class LateStop:  # finishes its run after a newer partial has told it to stop
            def __init__(self, inner):
                self.inner = inner

            def encode(self, ids, mask, run_options=None):
                out = self.inner.encode(ids, mask, run_options)
                if not newer_sent:
                    newer_sent.append(True)
                    eng.on_partial("I can't believe it")
                    assert run_options.terminate
                return out

        def sessions():
            made = real()
            return type(made)(LateStop(made.text), made.fusion)

        spec._make_sessions = sessions
        eng.on_partial("I can't")
        assert eng.wait_idle(60)
        s = eng.stats()
        r = eng.on_turn("I can't believe it", None, 1.0, duration=0.0)
    assert (s.partials_received, s.partials_superseded, s.partials_encoded) == (2, 1, 1)
    assert NoteCode.SPECULATIVE_TEXT in _codes(r)


def _speculator(hold: str, pace: Pace) -> TextSpeculator:
    """A speculator with measured figures ``pace`` (its models and sessions are never used here)."""
    spec = TextSpeculator(None, tuple, lambda: None, 4, try_hold=contextlib.nullcontext, hold=hold)  # type: ignore[arg-type]
    spec._pace = pace
    return spec


LATE = Pace(lead_ms=600.0, beside_ms_per_token=5.0, cold_ms_per_token=2.5)


@pytest.mark.parametrize("pace,tokens,budget,want", [
    (Pace(), 100, math.inf, False),  # nothing measured yet: beside the worker, to measure it
    (LATE, 100, math.inf, False),  # 500 ms beside the worker: in time
    (LATE, 130, math.inf, True),  # 650 ms: late; 325 ms holding the cores
    (LATE, 130, 320.0, False),  # ... but the worker would stride after 320 ms
    (Pace(lead_ms=600.0, beside_ms_per_token=5.0, held_ms_per_token=3.0, cold_ms_per_token=2.5), 130, 400.0, True),
    (Pace(lead_ms=600.0, beside_ms_per_token=5.0, held_ms_per_token=6.0), 130, math.inf, False),  # no faster
    (Pace(lead_ms=600.0, beside_ms_per_token=5.0), 130, math.inf, True),  # late, holding not yet measured: try it
])
def test_auto_holds_the_cores_only_when_a_run_beside_the_worker_would_end_after_the_turn(pace, tokens, budget, want):
    spec = _speculator("auto", pace)
    with spec._cond:
        assert spec._wants_hold(tokens, budget) is want


def test_hold_never_and_always_ignore_the_figures():
    late = Pace(lead_ms=10.0, beside_ms_per_token=5.0, cold_ms_per_token=1.0)
    early = Pace(lead_ms=1e6, beside_ms_per_token=5.0, cold_ms_per_token=1.0)
    for pace in (late, early):
        assert _speculator("never", pace)._wants_hold(100, math.inf) is False
        assert _speculator("always", pace)._wants_hold(100, 0.0) is True
    with pytest.raises(ValueError):
        _speculator("sometimes", late)
    with pytest.raises(ValueError):
        TextSpeculator(None, tuple, lambda: None, 4, hold="always")  # type: ignore[arg-type]  # no try_hold


def test_the_hold_budget_is_the_backlog_the_worker_absorbs_before_it_strides():
    """At 25 FPS with ``stride_backlog`` 8: 8 frame intervals (320 ms) with nothing waiting, less
    with frames waiting, none past the backlog; unbounded when the worker never strides or no
    frames stream."""
    ring = FrameRing(capacity=32)
    worker = VisionWorker(ring, None, None, None, Scheduler(), WorkerOptions(stride_backlog=8))  # type: ignore[arg-type]
    assert worker.hold_budget_ms() == math.inf  # no frames
    pixels = np.zeros((4, 4, 3), np.uint8).tobytes()
    for i in range(11):
        ring.push(pixels, i / FPS, i, "bgr8", 4, 4)
    worker._next = 11  # the worker is caught up
    assert worker.hold_budget_ms() == pytest.approx(320.0)
    worker._next = 8  # three frames wait
    assert worker.hold_budget_ms() == pytest.approx(200.0)
    worker._next = 0
    assert worker.hold_budget_ms() == 0.0
    exact = VisionWorker(ring, None, None, None, Scheduler(), WorkerOptions(stride="off"))  # type: ignore[arg-type]
    assert exact.hold_budget_ms() == math.inf
