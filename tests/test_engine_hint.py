"""The speech-start hint (Engine.begin_utterance), the tail face bound (tail_max_faces), frame
counting (frames_skipped / frames_failed) and use after close(), on stub bundles with the real
MTCNN graphs (exported with torch; skipped without it)."""

from __future__ import annotations

import pytest

pytest.importorskip("onnx")  # the stub bundle is written with onnx (not torch)

from stubs.make_stub_bundle import make_stub_bundle
from test_engine import FPS, blank_jpeg, face_jpegs, jpeg, opts  # noqa: F401 (fixtures)
from ugotme.runtime.engine import Engine, EngineClosedError, EngineOptions
from ugotme.runtime.notes import NoteCode
from ugotme.runtime.errors import TurnError, UGotMeError
from vision_scenes import MTCNN_ROLES, mtcnn_dir, speaker_scene  # noqa: F401 (fixture)

T0 = 0.04  # frames start just after the robot's sentence
LISTEN = 3  # face frames before the person starts speaking
SPEAK = 6  # face frames of the utterance
START = T0 + LISTEN / FPS  # the utterance's first frame
END = T0 + (LISTEN + SPEAK - 1) / FPS


@pytest.fixture(scope="module")
def face_bundle(tmp_path_factory, mtcnn_dir):
    files = {role: mtcnn_dir / f"{role}.onnx" for role in MTCNN_ROLES}
    return make_stub_bundle(tmp_path_factory.mktemp("hint"), mtcnn_files=files, max_frames=100)


def push_listen_then_speak(eng: Engine, frames: list[bytes], hint_at: str | None,
                           hint: float = START, person_id: str | None = None) -> None:
    """A robot turn, then LISTEN face frames while the person listens and SPEAK while they talk.
    hint_at: None (no hint), "start" (the hint arrives on time) or "late" (after 4 frames of
    speech were processed: the worker replays its track from the cache)."""
    eng.on_turn("How was your day?", 0.0, 0.01, from_robot=True)
    for i in range(LISTEN + SPEAK):
        if i == LISTEN and hint_at == "start":
            eng.wait_idle()
            eng.begin_utterance(hint, person_id=person_id)
        if i == LISTEN + 4 and hint_at == "late":
            eng.wait_idle()
            eng.begin_utterance(hint, person_id=person_id)
        eng.push_frame(frames[i % len(frames)], T0 + i / FPS, i)
    assert eng.wait_idle()


def no_worker_answer(bundle, frames, start: float, person_id: str | None = None, neutral=None):
    with Engine.from_bundle(bundle, opts(worker=False)) as eng:
        if neutral is not None:
            eng.register_neutral(*neutral)
        push_listen_then_speak(eng, frames, None)
        return eng.on_turn("It was great!", start, END, person_id=person_id)


def assert_same(a, b) -> None:
    assert (a.emotion, a.face_frames, a.frames_in_window, a.frames_skipped) == \
           (b.emotion, b.face_frames, b.frames_in_window, b.frames_skipped)
    for lab in a.probabilities:
        assert a.probabilities[lab] == pytest.approx(b.probabilities[lab], abs=1e-5)


@pytest.mark.parametrize("hint_at", ["start", "late"])
def test_hint_reuses_streamed_encodings_and_equals_the_no_worker_path(face_bundle, face_jpegs, hint_at):
    reference = no_worker_answer(face_bundle, face_jpegs, START)
    assert reference.face_frames == SPEAK
    with Engine.from_bundle(face_bundle, opts(vision_stride="off")) as eng:
        push_listen_then_speak(eng, face_jpegs, hint_at)
        # ASR's start is 10 ms off the VAD's: within hint_tolerance, taken as the hint
        r = eng.on_turn("It was great!", START + 0.01, END)
        s = eng.stats()
    assert_same(r, reference)
    assert s.faces_encoded_tail == 0 and s.faces_reused == SPEAK and s.frames_tail == 0
    assert s.utterance_hints == 1 and s.hints_used == 1


def test_without_the_hint_the_faces_are_encoded_at_the_turns_end(face_bundle, face_jpegs):
    """The contrast to the test above (same frames, same answer, but the tail does the work)."""
    reference = no_worker_answer(face_bundle, face_jpegs, START)
    with Engine.from_bundle(face_bundle, opts(vision_stride="off")) as eng:
        push_listen_then_speak(eng, face_jpegs, None)
        r = eng.on_turn("It was great!", START, END)
        s = eng.stats()
    assert_same(r, reference)
    assert s.faces_encoded_tail == SPEAK and s.faces_reused == 0 and s.hints_used == 0


def test_a_hint_outside_the_tolerance_is_not_used(face_bundle, face_jpegs):
    reference = no_worker_answer(face_bundle, face_jpegs, START + 0.1)
    with Engine.from_bundle(face_bundle, opts(vision_stride="off")) as eng:
        push_listen_then_speak(eng, face_jpegs, "start")
        r = eng.on_turn("It was great!", START + 0.1, END)  # 2.5 frames later than the hint
        s = eng.stats()
    assert_same(r, reference)
    assert r.face_frames == SPEAK - 3 and s.hints_used == 0 and s.faces_encoded_tail == SPEAK - 3


def test_hint_with_a_registered_person(face_bundle, face_jpegs):
    img, _ = speaker_scene()
    neutral = ("amy", jpeg(img[150:500, 420:860]))
    reference = no_worker_answer(face_bundle, face_jpegs, START, person_id="amy", neutral=neutral)
    with Engine.from_bundle(face_bundle, opts(vision_stride="off")) as eng:
        eng.register_neutral(*neutral)
        push_listen_then_speak(eng, face_jpegs, "start", person_id="amy")
        r = eng.on_turn("It was great!", START, END)  # the turn names no person: the hint's
        s = eng.stats()
    assert_same(r, reference)
    assert s.faces_encoded_tail == 0 and s.faces_reused == SPEAK


def test_a_hint_for_the_next_utterance_survives_the_current_turn(face_bundle, face_jpegs):
    """The hint of utterance B arrives before turn A is answered (ASR is slow): B still reuses."""
    with Engine.from_bundle(face_bundle, opts(vision_stride="off")) as eng:
        push_listen_then_speak(eng, face_jpegs, "start")
        b_start = END + 2 / FPS
        eng.begin_utterance(b_start)  # B begins; A's turn has not been answered yet
        assert eng.wait_idle()
        a = eng.on_turn("It was great!", START, END)
        assert a.face_frames == SPEAK and eng.stats().faces_reused == SPEAK  # A's are still cached
        for i in range(1, 6):
            eng.push_frame(face_jpegs[i % len(face_jpegs)], END + i / FPS, 100 + i)
        assert eng.wait_idle()
        before = eng.stats()
        b = eng.on_turn("And yours?", b_start, END + 5 / FPS)
        after = eng.stats()
    assert b.face_frames == 4
    assert after.faces_reused - before.faces_reused == 4
    # B's hint replaced A's (A's turn was not matched to a hint), and it survived A's turn
    assert after.faces_encoded_tail == before.faces_encoded_tail == 0 and after.hints_used == 1


def test_tail_max_faces_bounds_the_re_encoding(face_bundle, face_jpegs):
    """No hint, the person started after the worker's anchor: at most tail_max_faces faces are
    encoded at the end, spread over the turn, the rest skipped (counted) with a note."""
    with Engine.from_bundle(face_bundle, opts(stride_backlog=100, tail_max_faces=3)) as eng:
        push_listen_then_speak(eng, face_jpegs, None)
        r = eng.on_turn("It was great!", START, END)
        s = eng.stats()
    assert r.used_faces and r.face_frames == 3 and r.frames_skipped == SPEAK - 3
    assert r.face_frames + r.frames_skipped + r.frames_failed == r.frames_in_window == SPEAK
    assert s.faces_encoded_tail == 3
    assert NoteCode.TAIL_FACES_LIMITED in [n.code for n in r.notes]
    with pytest.raises(ValueError):
        EngineOptions.of(tail_max_faces=0)


def test_tail_max_faces_leaves_a_hinted_turn_whole(face_bundle, face_jpegs):
    """With the hint every face was encoded while streaming: nothing to bound, nothing skipped."""
    reference = no_worker_answer(face_bundle, face_jpegs, START)
    with Engine.from_bundle(face_bundle, opts(stride_backlog=100, tail_max_faces=3)) as eng:
        push_listen_then_speak(eng, face_jpegs, "start")
        r = eng.on_turn("It was great!", START, END)
    assert_same(r, reference)
    assert r.face_frames == SPEAK and NoteCode.TAIL_FACES_LIMITED not in [n.code for n in r.notes]


def test_decode_failures_are_not_counted_as_skipped(face_bundle, face_jpegs, blank_jpeg):
    with Engine.from_bundle(face_bundle, opts(worker=False, max_frames=2)) as eng:
        for i in range(3):
            eng.push_frame(face_jpegs[i], i / FPS, i)
        eng.push_frame(blank_jpeg[: len(blank_jpeg) // 2], 3 / FPS, 3)  # truncated JPEG
        r = eng.on_turn("hi", 0.0, 1.0)
    assert r.frames_in_window == 4 and r.face_frames == 2
    assert r.frames_skipped == 1 and r.frames_failed == 1  # beyond max_frames; undecodable


def test_use_after_close_is_a_clear_error(face_bundle, face_jpegs):
    eng = Engine.from_bundle(face_bundle, opts())
    with pytest.raises(TurnError):
        eng.begin_utterance(float("nan"))
    eng.close()
    eng.close()  # idempotent
    calls = [lambda: eng.push_frame(face_jpegs[0], 0.0, 0), lambda: eng.on_turn("hi", 0.0, 1.0),
             lambda: eng.begin_utterance(0.0), eng.reset,
             lambda: eng.register_neutral("amy", face_jpegs[0])]
    for call in calls:
        with pytest.raises(EngineClosedError, match="closed") as info:
            call()
        assert isinstance(info.value, UGotMeError)


def test_no_tail_frames_when_the_turn_has_streamed_faces(face_bundle, face_jpegs):
    """The worker is behind at the turn's end, but it already found the speaker in the window:
    the frames it had not reached are strided (counted), none are decoded at the end."""
    with Engine.from_bundle(face_bundle, opts()) as eng:
        for i in range(4):
            eng.push_frame(face_jpegs[i % len(face_jpegs)], i / FPS, i)
        assert eng.wait_idle()
        for i in range(4, 24):  # a burst: the turn comes before the worker can reach them
            eng.push_frame(face_jpegs[i % len(face_jpegs)], i / FPS, i)
        r = eng.on_turn("hi", 0.0, 1.0)
        s = eng.stats()
    assert r.used_faces and r.face_frames >= 4 and s.frames_tail == 0
    assert r.face_frames + r.frames_skipped + r.frames_failed == r.frames_in_window == 24
    with pytest.raises(ValueError):
        EngineOptions.of(tail_max_frames_with_faces=-1)
