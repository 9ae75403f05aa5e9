"""Turn end owns the cores: the vision worker parks mid-frame at the detector's and encoder's
yield points while a turn runs its graphs, finishes the parked frame afterwards (never lost, never
redone), and the turn's answer equals the no-worker path's. Real MTCNN and face-encoder graphs
(the default bundle) on scenes composed from the astronaut photo; the test holds the worker at a
yield point through the Engine's probe. (tests/test_scheduler.py and tests/test_schedule_fuzz.py
cover the scheduler torch-free.)"""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest

from ugotme.runtime.bundle.loader import open_bundle
from ugotme.runtime.bundle.manifest import ROLE_FACE
from ugotme.runtime.engine import Engine, EngineOptions
from ugotme.runtime.options import faces_fused
from ugotme.runtime.scheduling.scheduler import Phase
from vision_scenes import speaker_scene

FPS = 25.0


def _jpeg(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buf.tobytes()


@pytest.fixture(scope="module")
def scene_jpegs() -> list[bytes]:
    img, _ = speaker_scene()
    small = cv2.resize(img, (640, 360), interpolation=cv2.INTER_AREA)
    return [_jpeg(np.roll(small, 3 * i, axis=1)) for i in range(6)]


def _opts(**kw) -> EngineOptions:
    return EngineOptions.of(seed=0, use_faces="always", focus_every=0, vision_stride="off", **kw)


def _engine(bundle_dir, options: EngineOptions, probe) -> Engine:
    """An Engine over the bundle whose probe is ``probe`` (it holds the worker where a test wants)."""
    skip = () if faces_fused(options.turn.use_faces, open_bundle(bundle_dir).manifest) else (ROLE_FACE,)
    return Engine(open_bundle(bundle_dir, options.bundle_options(), skip_roles=skip), options, probe=probe)


class Hold:
    """A probe that holds the worker at the first yield point ``where`` for which ``when()`` holds,
    until ``go`` is set."""

    def __init__(self, where: str, when=lambda: True) -> None:
        self.where, self.when = where, when
        self.reached, self.go = threading.Event(), threading.Event()

    def __call__(self, point: str) -> None:
        if point == self.where and not self.reached.is_set() and self.when():
            self.reached.set()
            assert self.go.wait(30)


HELD = (Phase.YIELDING, Phase.PARKED, Phase.PARKED_IN_BATCH, Phase.FLUSHING, Phase.FINISHING, Phase.TURN)


def _turn_while_held(eng: Engine, text: str, go: threading.Event):
    """Answer a turn on its own thread; once it holds the cores, let the held frame go on."""
    result: list = []
    turn = threading.Thread(target=lambda: result.append(eng.on_turn(text, 0.0, 1.0)))
    turn.start()
    deadline = time.monotonic() + 30
    while eng._parts.scheduler.phase not in HELD and time.monotonic() < deadline:
        time.sleep(0.001)  # until the turn holds the cores
    go.set()  # the held frame goes on to its yield point, where it parks
    turn.join(60)
    assert not turn.is_alive() and result
    return result[0]


@pytest.mark.parametrize("where, partial", [("yield", False), ("yield_in_encode", False),
                                            ("yield_in_encode", True)])
def test_a_turn_parks_the_frame_in_flight_which_is_finished_later(default_bundle, scene_jpegs, where, partial):
    """The worker is held inside a frame's cascade (or a batch of face encodings) when the turn
    arrives: it parks there (the text encoder runs while it is parked; a batch of the queued crops
    the turn asked for goes on instead), the frame is finished after the text encoder, every frame
    is decoded exactly once, and the answer equals the no-worker path's. With the text speculated
    from a partial, the turn waits on the parked batch at once, which then runs on both cores."""
    with Engine.from_bundle(default_bundle, _opts(worker=False)) as cold:
        for i, data in enumerate(scene_jpegs):
            cold.push_frame(data, i / FPS, i)
        want = cold.on_turn("I can't believe it, that's amazing!", 0.0, 1.0)

    text_said = "I can't believe it, that's amazing!"
    hold = Hold(where)
    with _engine(default_bundle, _opts(), hold) as eng:
        p = eng._parts
        spec, encoder, sched = p.face_speculation, p.encoder, p.scheduler
        real_flush, real_split = spec.flush, encoder._run_split
        depth, max_depth, split_by = [0], [0], []

        def flush(*a):  # a flush never starts inside another (they share the batch buffer)
            depth[0] += 1
            max_depth[0] = max(max_depth[0], depth[0])
            try:
                return real_flush(*a)
            finally:
                depth[0] -= 1

        def run_split(batch):  # on the worker's thread: whether the turn waits on this batch now
            split_by.append((threading.current_thread().name, sched.hurried()))
            return real_split(batch)

        spec.flush = flush  # type: ignore[method-assign]
        encoder._run_split = run_split  # type: ignore[method-assign]
        parked_while_encoding: list[bool] = []
        text = p.models.text
        real_encode = text.encode

        def idle() -> bool:  # parked at a yield point, or done with the queued crops, between units
            return sched.phase in (Phase.PARKED, Phase.PARKED_IN_BATCH, Phase.TURN)

        def encode(ids, mask, *rest):
            until = time.monotonic() + 30  # the held frame reaches its yield point once released
            while not idle() and time.monotonic() < until:
                time.sleep(0.001)
            parked_while_encoding.append(idle())
            return real_encode(ids, mask, *rest)

        text.encode = encode  # type: ignore[method-assign]
        for i, data in enumerate(scene_jpegs):
            eng.push_frame(data, i / FPS, i)
        assert hold.reached.wait(30)
        if partial:  # encoded by the speculator while the worker is held
            eng.on_partial(text_said)
            assert p.text_speculator.wait_idle(30)
            text.encode = real_encode  # type: ignore[method-assign]
            parked_while_encoding.append(True)
        got = _turn_while_held(eng, text_said, hold.go)
        assert parked_while_encoding == [True]
        # flushes never nest; held inside one (encoder) there is one, while a frame held in its
        # detector may meet the turn before it asks for its queued crops (none then)
        assert max_depth[0] == (1 if where == "yield_in_encode" else max_depth[0]) and max_depth[0] <= 1
        # only a batch a turn waits on is split by the worker: at once after a speculated text;
        # without one only if the queued crops outlast the text encoder (timing: either may happen)
        worker_splits = [waits for name, waits in split_by if name == "ugotme-vision"]
        assert all(worker_splits) and (bool(worker_splits) if partial else True)
        assert eng.wait_idle(60)
        s = eng.stats()
    # a batch of the crops the turn asked for (encode_queued) goes on instead of parking
    assert s.frames_parked >= (0 if where == "yield_in_encode" and not partial else 1)
    assert s.frames_decoded == len(scene_jpegs)  # the parked frame was finished, none redone or lost
    assert s.frames_overwritten == 0 and s.decode_errors == 0
    assert got.face_frames == want.face_frames == len(scene_jpegs)
    for lab, prob in want.probabilities.items():
        assert got.probabilities[lab] == pytest.approx(prob, abs=1e-5)


def test_turns_while_streaming_keep_every_frame(default_bundle, scene_jpegs):
    """Frames pushed while turns come: each frame is processed once (worker or tail), whatever
    frame a turn interrupted."""
    with Engine.from_bundle(default_bundle, _opts()) as eng:
        t = 0.0
        for turn in range(3):
            start = t
            for i in range(8):
                eng.push_frame(scene_jpegs[i % len(scene_jpegs)], t, turn * 10 + i)
                t += 1 / FPS
                time.sleep(0.005)
            r = eng.on_turn(f"turn number {turn}", start, t)
            assert r.frames_in_window == 8 and r.face_frames == 8
        assert eng.wait_idle(60)
        s = eng.stats()
    assert s.frames_decoded == 24 and s.frames_strided == 0 and s.frames_overwritten == 0


def test_a_tail_split_over_two_threads_encodes_as_one(default_bundle, scene_jpegs):
    """The turn's tail encodes its faces on two threads (one session, both cores): the same
    embeddings as one thread's batches."""
    with Engine.from_bundle(default_bundle, _opts(worker=False)) as eng:
        for i, data in enumerate(scene_jpegs):
            eng.push_frame(data, i / FPS, i)
        r = eng.on_turn("hello", 0.0, 1.0)
        assert r.face_frames == len(scene_jpegs)
        store = eng._parts.store
        refs = eng._parts.ring.window(0.0, 1.0)
        slots = [ref.slot for ref in refs]
        keys = [("test", i) for i in range(len(slots))]
        neutral = np.zeros(eng._parts.preprocessor.shape, np.float32)
        store.preprocess_crop(slots[0], neutral)
        store.encode_slots(slots, keys, neutral, threads=1)
        one = np.stack([store.embedding(ref) for ref in refs])
        store.encode_slots(slots, keys, neutral, threads=2)
        two = np.stack([store.embedding(ref) for ref in refs])
    assert np.abs(one).max() > 0
    np.testing.assert_allclose(two, one, atol=1e-5)


def _phase_at_turn_end(eng: Engine) -> list:
    """The scheduler's phase each time a turn ends (DialogueState.end_turn, inside the hold)."""
    p = eng._parts
    seen: list = []
    real_end = p.dialogue.end_turn

    def end_turn(*a, **kw):
        seen.append(p.scheduler.phase)
        real_end(*a, **kw)

    p.dialogue.end_turn = end_turn  # type: ignore[method-assign]
    return seen


def test_a_text_only_turn_does_not_wait_for_the_parked_frame(default_bundle, scene_jpegs):
    """Faces not fused (use_faces="auto", untrained encoder), bounded mode: the turn reads the
    store while the worker stays parked mid-frame, answers as the no-worker path, and the parked
    frame is finished after the turn (decoded once, the stream restarted after it)."""
    text = "I can't believe it, that's amazing!"
    with Engine.from_bundle(default_bundle, EngineOptions.of(seed=0, worker=False)) as cold:
        want = cold.on_turn(text, 0.0, 1.0)
    hold = Hold("yield")
    with _engine(default_bundle, EngineOptions.of(seed=0, focus_every=0), hold) as eng:
        phases = _phase_at_turn_end(eng)
        for i, data in enumerate(scene_jpegs):
            eng.push_frame(data, i / FPS, i)
        assert hold.reached.wait(30)
        got = _turn_while_held(eng, text, hold.go)
        assert eng.wait_idle(60)
        s = eng.stats()
    assert phases == [Phase.PARKED]  # the turn's vision bookkeeping ran with the frame parked
    assert s.frames_decoded == len(scene_jpegs) and s.frames_overwritten == 0
    assert got.probabilities == pytest.approx(want.probabilities, abs=1e-6)


def test_a_cold_faces_turn_has_the_worker_encode_its_queued_crops_beside_the_text_encoder(
        default_bundle, scene_jpegs):
    """The worker is parked inside the last frame with five crops queued when a turn whose faces
    reach the fusion runs its text encoder: the worker encodes those crops meanwhile (the turn's
    tail has only the parked frame's face left), and the answer equals the no-worker path's."""
    with Engine.from_bundle(default_bundle, _opts(worker=False)) as cold:
        for i, data in enumerate(scene_jpegs):
            cold.push_frame(data, i / FPS, i)
        want = cold.on_turn("Nobody told me about the party.", 0.0, 1.0)

    box: dict = {}
    hold = Hold("yield", when=lambda: box["eng"]._parts.store.counters.frames_decoded == len(scene_jpegs) - 1)
    with _engine(default_bundle, _opts(encode_batch=16), hold) as eng:
        box["eng"] = eng
        spec = eng._parts.face_speculation
        queued_before: list[int] = []
        queued_during: list[int] = []
        text = eng._parts.models.text
        real_encode = text.encode

        def encode(ids, mask, *rest):
            queued_before.append(spec.pending)
            hold.go.set()
            until = time.monotonic() + 30
            while spec.pending and time.monotonic() < until:
                time.sleep(0.001)
            queued_during.append(spec.pending)
            return real_encode(ids, mask, *rest)

        text.encode = encode  # type: ignore[method-assign]
        for i, data in enumerate(scene_jpegs):
            eng.push_frame(data, i / FPS, i)
        assert hold.reached.wait(30)
        got = eng.on_turn("Nobody told me about the party.", 0.0, 1.0)
        s = eng.stats()
    assert queued_before == [len(scene_jpegs) - 1] and queued_during == [0]
    assert s.faces_encoded_stream >= len(scene_jpegs) - 1  # by the worker (the parked frame's: either)
    assert got.face_frames == want.face_frames == len(scene_jpegs)
    for lab, prob in want.probabilities.items():
        assert got.probabilities[lab] == pytest.approx(prob, abs=1e-5)


def test_a_bounded_faces_turn_leaves_the_frame_in_flight_to_the_worker(default_bundle, scene_jpegs):
    """Bounded mode (the deployment's), faces fused, the window already holding speaker crops: the
    turn does not wait for the frame the worker has parked in its detector: it answers from the
    frames before (as the no-worker path over those frames); the parked frame is finished after
    the turn, decoded once, and its crop (queued after the turn ended) is not encoded."""
    text = "Nobody told me about the party."
    n = len(scene_jpegs)
    with Engine.from_bundle(default_bundle, _opts(worker=False)) as cold:
        for i, data in enumerate(scene_jpegs[:-1]):
            cold.push_frame(data, i / FPS, i)
        want = cold.on_turn(text, 0.0, 1.0)
    box: dict = {}
    hold = Hold("yield", when=lambda: box["eng"]._parts.store.counters.frames_decoded == n - 1)
    with _engine(default_bundle, EngineOptions.of(seed=0, use_faces="always", focus_every=0, encode_batch=16),
                 hold) as eng:
        box["eng"] = eng
        for i, data in enumerate(scene_jpegs):
            eng.push_frame(data, i / FPS, i)
        assert hold.reached.wait(30)
        got = _turn_while_held(eng, text, hold.go)  # it does not wait for the parked frame
        assert eng.wait_idle(60)
        s = eng.stats()
    assert got.face_frames == want.face_frames == n - 1
    assert got.frames_in_window == n and got.frames_skipped == 1
    assert s.frames_decoded == n and s.frames_strided == 0 and s.frames_overwritten == 0
    # the queued crops were encoded by the worker beside the text encoder; the parked frame's own
    # crop, queued after the turn had ended, was dropped with the restarted speculation
    assert s.faces_encoded_stream == n - 1 and s.faces_reused == n - 1 and s.faces_encoded_tail == 0
    for lab, prob in want.probabilities.items():
        assert got.probabilities[lab] == pytest.approx(prob, abs=1e-5)


def test_after_a_partial_the_worker_encodes_each_crop_as_it_comes(default_bundle, scene_jpegs):
    """Faces fused: once an interim transcript came, the worker encodes each speaker crop right
    after its frame (batches of one) instead of waiting for a full batch, until the turn ends."""
    with Engine.from_bundle(default_bundle, _opts(encode_batch=16)) as eng:
        spec = eng._parts.face_speculation
        real_flush = spec.flush
        limits: list = []

        def flush(limit=None):
            limits.append(limit)
            return real_flush(limit)

        spec.flush = flush  # type: ignore[method-assign]
        seq = 0

        def push(count: int) -> None:
            nonlocal seq
            for _ in range(count):
                eng.push_frame(scene_jpegs[seq % len(scene_jpegs)], seq / FPS, seq)
                seq += 1
                assert eng.wait_idle(30)

        push(3)
        before = list(limits)
        eng.on_partial("I can't believe")
        push(3)
        during = limits[len(before):]
        eng.on_turn("I can't believe it", 0.0, seq / FPS)
        mark = len(limits)
        push(3)
        after = limits[mark:]
    assert 1 not in before and 1 not in after  # idle flushes only (limit None): batch 16 not reached
    assert during.count(1) == 3  # one crop per frame, as each frame was processed
