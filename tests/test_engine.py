"""The Engine end to end on stub bundles: turns, robot turns, reset, bad input, threads, timestamp
windows, worker vs no worker. Real faces come from real MTCNN graphs (exported with torch; those
tests skip without it) combined with the stub encoders."""

from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest

pytest.importorskip("onnx")  # the stub bundle is written with onnx (not torch)

from stubs.make_stub_bundle import make_stub_bundle
from ugotme.runtime.engine import Engine, EngineOptions, NeutralFaceError
from ugotme.runtime.notes import Note, NoteCode
from ugotme.runtime.errors import FrameDecodeError, TurnError
from ugotme.runtime.bundle.manifest import LABELS
from ugotme.runtime.turn.policy import DEFAULT_EXPRESSIONS
from vision_scenes import MTCNN_ROLES, canvas, mtcnn_dir, speaker_scene  # noqa: F401 (fixture)

FPS = 25.0


@pytest.fixture(scope="module")
def stub_bundle(tmp_path_factory):
    return make_stub_bundle(tmp_path_factory.mktemp("stub"))


@pytest.fixture(scope="module")
def face_bundle(tmp_path_factory, mtcnn_dir):
    files = {role: mtcnn_dir / f"{role}.onnx" for role in MTCNN_ROLES}
    return make_stub_bundle(tmp_path_factory.mktemp("faces"), mtcnn_files=files, max_frames=100)


def jpeg(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buf.tobytes()


@pytest.fixture(scope="module")
def face_jpeg() -> bytes:
    img, _ = speaker_scene()
    return jpeg(cv2.resize(img, (640, 360), interpolation=cv2.INTER_AREA))


@pytest.fixture(scope="module")
def face_jpegs() -> list[bytes]:
    """Six frames of the speaker scene with the speaker moving a little (different pixels)."""
    img, _ = speaker_scene()
    small = cv2.resize(img, (640, 360), interpolation=cv2.INTER_AREA)
    return [jpeg(np.roll(small, 2 * i, axis=1)) for i in range(6)]


@pytest.fixture(scope="module")
def blank_jpeg() -> bytes:
    return jpeg(cv2.resize(canvas(), (640, 360)))


def opts(**kw) -> EngineOptions:
    # The stub bundles' face encoders are untrained: these tests exercise the face path anyway.
    kw.setdefault("use_faces", "always")
    # Whole-frame detection in the worker too, so its boxes equal the no-worker path's
    # (focus detection has its own tests in test_focus_detect.py).
    kw.setdefault("focus_every", 0)
    return EngineOptions.of(seed=0, **kw)


def check_answer(r, text_only: bool) -> None:
    assert r.emotion in LABELS and r.expression in DEFAULT_EXPRESSIONS[r.emotion]
    assert set(r.probabilities) == set(LABELS)
    assert abs(sum(r.probabilities.values()) - 1.0) < 1e-9
    assert r.used_faces is (not text_only)
    assert r.timings.total_ms > 0 and r.timings.text_encoder_ms > 0 and r.timings.fusion_ms > 0
    assert r.bundle_version.startswith("stub@") and "fusion" in r.untrained_components


def test_turn_without_frames_is_answered_from_text(stub_bundle):
    with Engine.from_bundle(stub_bundle, opts()) as eng:
        r = eng.on_turn("I got the job!", 0.0, 1.5, speaker="Ross")
        check_answer(r, text_only=True)
        assert r.face_frames == 0 and r.frames_in_window == 0 and not r.from_robot
        assert [n.code for n in r.notes] == [NoteCode.NO_FRAMES]
        r2 = eng.on_turn("Really?", None, 3.0, duration=1.0)
        assert r2.turn_id == r.turn_id + 1
        assert eng.stats().turns == 2


def test_turn_sessions_spin_inside_a_run_only_and_vision_sessions_never(stub_bundle):
    from ugotme.runtime.bundle.loader import open_bundle
    from ugotme.runtime.bundle.manifest import ROLE_FUSION, ROLE_TEXT

    def config(session, key):
        return session.get_session_options().get_session_config_entry(key)

    for turn_spinning, want in ((True, "1"), (False, "0")):
        bundle = open_bundle(stub_bundle, EngineOptions.of(turn_spinning=turn_spinning).bundle_options())
        for role, session in bundle.sessions.items():
            turn = role in (ROLE_TEXT, ROLE_FUSION)
            assert config(session, "session.intra_op.allow_spinning") == (want if turn else "0"), role
            assert config(session, "session.force_spinning_stop") == (want if turn else "0"), role


def test_robot_turns_join_the_context_and_reset_forgets(stub_bundle):
    with Engine.from_bundle(stub_bundle, opts()) as eng, Engine.from_bundle(stub_bundle, opts()) as fresh:
        robot = eng.on_turn("I am so sorry to hear that.", 0.0, 1.0, from_robot=True)
        assert robot.emotion is None and robot.expression is None and robot.probabilities == {}
        assert robot.from_robot and [n.code for n in robot.notes] == [NoteCode.ROBOT_TURN]
        after_robot = eng.on_turn("thanks", 1.0, 2.0)
        alone = fresh.on_turn("thanks", 1.0, 2.0)
        assert after_robot.probabilities != alone.probabilities  # the robot's words are in the context
        eng.reset()
        fresh.reset()
        assert eng.on_turn("thanks", 3.0, 4.0).probabilities == fresh.on_turn("thanks", 3.0, 4.0).probabilities
        assert eng.stats().robot_turns == 1


def test_bad_turns_are_errors_and_change_nothing(stub_bundle):
    with Engine.from_bundle(stub_bundle, opts()) as eng:
        first = eng.on_turn("hello", 0.0, 1.0)
        for kwargs in (dict(text="", start=0.0, end=1.0), dict(text="  ", start=0.0, end=1.0),
                       dict(text="x", start=2.0, end=1.0), dict(text="x", start=None, end=1.0),
                       dict(text="x", start=float("nan"), end=1.0), dict(text="x", start=None, end=1.0, duration=-1)):
            with pytest.raises(TurnError):
                eng.on_turn(**kwargs)
        assert eng.stats().turn_errors == 6
        eng.reset()
        assert eng.on_turn("hello", 0.0, 1.0).probabilities == first.probabilities
        huge = eng.on_turn("blah " * 100_000 + "the end", 0.0, 1.0)  # 500 kB of text: truncated left
        check_answer(huge, text_only=True)


@pytest.mark.parametrize("text, speaker", [
    ("Nice to meet you \udc80 too.", None),  # a lone surrogate (valid JSON escape, not a character)
    ("\ud83d\ude00 split pair", None),  # two surrogates are not one character in a str
    ("nul \x00 inside", None), ("escape \x1b[31m", None), ("c1 \x85", None),
    ("fine", "Ann\udc80"), ("fine", "Ann\x07"),
])
def test_malformed_text_never_enters_the_context(stub_bundle, text, speaker):
    """Refused where it enters (robot and human turns alike), so later turns are unaffected."""
    with Engine.from_bundle(stub_bundle, opts()) as eng, Engine.from_bundle(stub_bundle, opts()) as fresh:
        for from_robot in (True, False):
            with pytest.raises(TurnError):
                eng.on_turn(text, 0.0, 1.0, speaker=speaker, from_robot=from_robot)
        assert eng.stats().turn_errors == 2 and eng.stats().turns == 0
        ok = "tabs\tand\nnew lines are fine \U0001f600"
        assert eng.on_turn(ok, 1.0, 2.0).probabilities == fresh.on_turn(ok, 1.0, 2.0).probabilities


def test_a_failed_turn_leaves_the_context_as_it_was(stub_bundle):
    """A failure inside inference (injected into the text encoder for one turn) changes nothing:
    the next turn gets exactly the answer it gets on an engine that never saw the failed one."""
    with Engine.from_bundle(stub_bundle, opts()) as eng, Engine.from_bundle(stub_bundle, opts()) as fresh:
        for e in (eng, fresh):
            e.on_turn("Hello, I am Ameca.", 0.0, 1.0, from_robot=True)
        real = eng._parts.models.text.encode
        calls = []

        def failing_once(ids, mask):
            calls.append(1)
            if len(calls) == 1:
                raise RuntimeError("injected text encoder failure")
            return real(ids, mask)

        eng._parts.models.text.encode = failing_once
        with pytest.raises(RuntimeError, match="injected"):
            eng.on_turn("this turn fails", 1.0, 2.0)
        after = eng.on_turn("how are you?", 2.0, 3.0)
        expected = fresh.on_turn("how are you?", 2.0, 3.0)
        assert len(calls) == 2
        assert after.probabilities == expected.probabilities and after.emotion == expected.emotion
        check_answer(after, text_only=True)
        assert [t.text for t in eng._parts.dialogue.context()] == [t.text for t in fresh._parts.dialogue.context()]


def test_training_prompt_refuses_a_robot_turn_it_could_not_render(stub_bundle):
    """The training prompt names speakers: a robot turn without one is refused when it arrives
    (stored, it would fail every later turn)."""
    with Engine.from_bundle(stub_bundle, opts(prompt="training")) as eng:
        with pytest.raises(TurnError, match="speaker"):
            eng.on_turn("Hello!", 0.0, 1.0, from_robot=True)
        eng.on_turn("Hello!", 0.0, 1.0, from_robot=True, speaker="Ameca")
        check_answer(eng.on_turn("hi there", 1.0, 2.0, speaker="Ann"), text_only=True)


def test_frame_limits_are_checked_before_decoding(stub_bundle):
    """seq must fit 64 bits; each side <= 16384 and at most max_frame_pixels, for raw frames from
    the header and for JPEG from its frame header, before anything is decoded."""
    wide = cv2.imencode(".jpg", np.zeros((16, 16385, 3), np.uint8))[1].tobytes()
    small = cv2.imencode(".jpg", np.zeros((100, 200, 3), np.uint8))[1].tobytes()
    with Engine.from_bundle(stub_bundle, opts(max_frame_pixels=200 * 100, max_frame_bytes=1 << 16)) as eng:
        for seq in (2**63, 2**64, -1):
            with pytest.raises(FrameDecodeError, match="seq"):
                eng.push_frame(small, 0.0, seq)
        with pytest.raises(FrameDecodeError, match="16384"):
            eng.push_frame(wide, 0.0, 1)
        eng.push_frame(small, 0.0, 2)  # 20,000 pixels: at the limit
        with pytest.raises(FrameDecodeError, match="pixels"):
            eng.push_frame(cv2.imencode(".jpg", np.zeros((101, 200, 3), np.uint8))[1].tobytes(), 0.0, 3)
        with pytest.raises(FrameDecodeError, match="pixels"):
            eng.push_frame(bytes(101 * 200 * 3), 0.0, 4, fmt="bgr8", width=200, height=101)
        with pytest.raises(FrameDecodeError, match="16384"):
            eng.push_frame(small, 0.0, 5, width=2**64, height=100)
        assert eng.wait_idle()
        s = eng.stats()
        assert s.frames_refused == 7 and s.frames_decoded == 1 and s.decode_errors == 0


def test_bad_frames_are_counted_and_nothing_buffered_is_lost(stub_bundle, blank_jpeg):
    with Engine.from_bundle(stub_bundle, opts(max_frame_bytes=len(blank_jpeg) + 100)) as eng:
        for i in range(3):
            eng.push_frame(blank_jpeg, i / FPS, i)
        with pytest.raises(FrameDecodeError, match="exceeds"):
            eng.push_frame(b"\xff\xd8" + b"\x00" * (len(blank_jpeg) + 200) + b"\xff\xd9", 0.2, 10)
        with pytest.raises(FrameDecodeError):
            eng.push_frame(b"\x00" * 10, 0.2, 11, fmt="bgr8", width=4, height=4)
        with pytest.raises(FrameDecodeError):
            eng.push_frame(b"abc", 0.2, 12, fmt="png")
        eng.push_frame(blank_jpeg[: len(blank_jpeg) // 2], 0.21, 13)  # truncated JPEG
        eng.push_frame(b"\xff\xd8" + bytes(range(256)) * 4 + b"\xff\xd9", 0.22, 14)  # corrupt JPEG
        eng.push_frame(np.zeros((8, 8, 3), np.uint8), 0.23, 15, fmt="bgr8", width=8, height=8)  # raw, fine
        assert eng.wait_idle()
        r = eng.on_turn("what was that?", 0.0, 1.0)
        s = eng.stats()
        assert s.frames_received == 9 and s.frames_refused == 3
        assert s.decode_errors == 2 and s.frames_decoded == 4
        assert r.frames_in_window == 6 and not r.used_faces
        assert NoteCode.NO_SPEAKER_FACE in [n.code for n in r.notes]


def test_faces_are_used_and_selected_by_timestamp(face_bundle, face_jpegs, blank_jpeg):
    with Engine.from_bundle(face_bundle, opts(vision_stride="off")) as eng:  # no load-dependent strides
        for i, data in enumerate(face_jpegs):  # faces during [0, 0.2]
            eng.push_frame(data, i / FPS, i)
        for i in range(4):  # an empty room during [1.0, 1.12]
            eng.push_frame(blank_jpeg, 1.0 + i / FPS, 100 + i)
        eng.push_frame(face_jpegs[0], 0.5, 200)  # a late frame with an older timestamp
        r = eng.on_turn("look at me", 0.0, 0.5)
        check_answer(r, text_only=False)
        assert r.face_frames == 7 and r.frames_in_window == 7
        empty = eng.on_turn("anyone?", 0.9, 1.2)
        assert not empty.used_faces and empty.frames_in_window == 4
        s = eng.stats()
        assert s.out_of_order_frames == 1 and s.faces_found >= 7


def test_untrained_face_encoder_faces_found_but_not_fused(face_bundle, face_jpegs):
    """use_faces="auto" with an untrained face encoder: same answer as text alone, and it says so."""
    answers = {}
    for mode in ("auto", "never", "always"):
        with Engine.from_bundle(face_bundle, opts(vision_stride="off", use_faces=mode)) as eng:
            for i, data in enumerate(face_jpegs):
                eng.push_frame(data, i / FPS, i)
            answers[mode] = eng.on_turn("look at me", 0.0, 0.5)
    auto, never, always = answers["auto"], answers["never"], answers["always"]
    assert not auto.used_faces and auto.face_frames == 0
    assert any(n.code is NoteCode.FACES_NOT_USED and n.values["encoder"] == "untrained" for n in auto.notes)
    assert auto.probabilities == pytest.approx(never.probabilities, abs=1e-6)
    assert always.used_faces and always.face_frames == len(face_jpegs)
    assert always.probabilities != pytest.approx(auto.probabilities, abs=1e-6)


def test_max_frames_and_uniform_selection(face_bundle, face_jpegs):
    for selection in ("first", "uniform"):
        with Engine.from_bundle(face_bundle, opts(max_frames=3, frame_selection=selection, worker=False)) as eng:
            for i, data in enumerate(face_jpegs):
                eng.push_frame(data, i / FPS, i)
            r = eng.on_turn("hi", 0.0, 1.0)
            assert r.face_frames == 3 and r.frames_skipped == 3 and r.frames_in_window == 6


def run_dialogue(bundle, face_jpegs, blank_jpeg, **kw):
    """Two human turns and a robot turn over timed frames; returns the results and final stats."""
    with Engine.from_bundle(bundle, opts(**kw)) as eng:
        results = []
        t = 0.0
        for turn, (text, n_face, n_blank) in enumerate([("hello robot", 6, 2), ("how are you?", 4, 0)]):
            start = t
            for i in range(n_face):
                eng.push_frame(face_jpegs[i % len(face_jpegs)], t, turn * 100 + i)
                t += 1 / FPS
            for i in range(n_blank):
                eng.push_frame(blank_jpeg, t, turn * 100 + 50 + i)
                t += 1 / FPS
            eng.wait_idle()
            results.append(eng.on_turn(text, start, t - 1 / FPS / 2))
            results.append(eng.on_turn("I am fine.", t, t + 0.01, from_robot=True))
            t += 0.02
        return results, eng.stats()


def test_worker_and_no_worker_give_the_same_result(face_bundle, face_jpegs, blank_jpeg):
    with_worker, s1 = run_dialogue(face_bundle, face_jpegs, blank_jpeg, worker=True, vision_stride="off")
    without, s2 = run_dialogue(face_bundle, face_jpegs, blank_jpeg, worker=False)
    for a, b in zip(with_worker, without):
        assert (a.emotion, a.face_frames, a.frames_in_window, a.used_faces) == \
               (b.emotion, b.face_frames, b.frames_in_window, b.used_faces)
        for lab in a.probabilities:
            assert a.probabilities[lab] == pytest.approx(b.probabilities[lab], abs=1e-5)
    assert with_worker[0].face_frames == 6 and with_worker[2].face_frames == 4
    assert s1.faces_reused > 0 and s1.frames_tail == 0  # the worker did the streaming work
    assert s2.faces_reused == 0 and s2.frames_tail == 12


def test_registered_neutral_face(face_bundle, face_jpegs, blank_jpeg):
    with Engine.from_bundle(face_bundle, opts(worker=False)) as eng:
        img, _ = speaker_scene()
        eng.register_neutral("amy", jpeg(img[150:500, 420:860]))
        with pytest.raises(NeutralFaceError):
            eng.register_neutral("nobody", blank_jpeg)
        for i, data in enumerate(face_jpegs):
            eng.push_frame(data, i / FPS, i)
        plain = eng.on_turn("hi", 0.0, 1.0)
        eng.reset()
        known = eng.on_turn("hi", 0.0, 1.0, person_id="amy")
        unknown = eng.on_turn("hi", 0.0, 1.0, person_id="bob")
        assert known.used_faces and known.probabilities != plain.probabilities
        assert Note(NoteCode.NO_NEUTRAL_FOR_PERSON, {"person_id": "bob"}) in unknown.notes


def test_frames_and_turns_from_two_threads(face_bundle, face_jpegs):
    with Engine.from_bundle(face_bundle, opts()) as eng:
        errors: list[BaseException] = []

        def feed() -> None:
            try:
                for i in range(40):
                    eng.push_frame(face_jpegs[i % len(face_jpegs)], i / FPS, i)
            except BaseException as exc:  # noqa: BLE001 - reported below
                errors.append(exc)

        feeder = threading.Thread(target=feed)
        feeder.start()
        results = [eng.on_turn(f"turn {k}", k * 0.5, k * 0.5 + 0.48) for k in range(3)]
        feeder.join()
        assert not errors
        eng.wait_idle()
        final = eng.on_turn("last", 0.0, 1.6)
        s = eng.stats()
        assert s.frames_received == 40 and s.turns == 4 and s.worker_running
        assert s.frames_decoded + s.frames_strided + s.frames_overwritten >= 40
        assert final.frames_in_window == 40 and final.used_faces
        assert all(r.emotion in LABELS for r in results)


def test_options_are_validated():
    with pytest.raises(ValueError):
        EngineOptions.of(frame_selection="random")
    with pytest.raises(ValueError):
        EngineOptions.of(vision_stride="sometimes")
    with pytest.raises(TypeError):  # a flat name that is no option
        EngineOptions.of(max_frame=5)
    opts5 = EngineOptions().replace(max_frames=5, speculate=False)
    assert opts5.turn.max_frames == 5 and not opts5.speculation.text and opts5.vision == EngineOptions().vision
    assert EngineOptions.of(**opts5.to_flat()) == opts5  # what session.json records loads back


def test_exact_and_dynamic_padding(tmp_path):
    """The stub fusion is the masked variant, so both paddings must give the same answer; the
    inputs' shapes follow FusionConfig.padding."""
    from ugotme.runtime.turn.fusion import pad_faces, softmax

    answers = []
    for padding in ("exact", "dynamic"):
        bundle = make_stub_bundle(tmp_path / padding, padding=padding, max_frames=10)
        with Engine.from_bundle(bundle, opts(worker=False)) as eng:
            cfg = eng.manifest.fusion
            faces, mask = pad_faces(np.ones((3, 512), np.float32), cfg)
            assert faces.shape == ((1, 10, 512) if padding == "exact" else (1, 3, 512))
            assert mask.sum() == 3 and faces[0, 3:].sum() == 0
            none, none_mask = pad_faces(np.zeros((0, 512), np.float32), cfg)
            assert none.shape[1] == (10 if padding == "exact" else 1) and none_mask.sum() == 0
            answers.append(eng.on_turn("no frames at all", 0.0, 1.0).probabilities)
    assert answers[0] == pytest.approx(answers[1], abs=1e-6)
    p = softmax(np.array([[1000.0, 0.0, -1000.0]]))
    assert np.isfinite(p).all() and p[0, 0] == pytest.approx(1.0)


def test_worker_strides_under_load_and_bounds_the_tail(face_bundle, face_jpegs):
    """A burst far above what the worker can process: frames are strided (counted, not used) and
    at most tail_max_frames unprocessed frames are processed at the turn's end."""
    with Engine.from_bundle(face_bundle, opts(stride_backlog=2, tail_max_frames=1)) as eng:
        for i in range(30):  # pushed at once: the worker is far behind
            eng.push_frame(face_jpegs[i % len(face_jpegs)], i / FPS, i)
        r = eng.on_turn("quick", 0.0, 30 / FPS)
        s = eng.stats()
        assert r.frames_in_window == 30 and r.used_faces
        assert s.frames_strided > 0 and s.frames_tail <= 1
        # the frames the tail left out are counted as strided at the turn's end, and only those
        skipped = [n.values["frames"] for n in r.notes if n.code == NoteCode.TAIL_FRAMES_SKIPPED]
        assert s.frames_strided_turn_end == sum(skipped) <= s.frames_strided
        assert r.face_frames + r.frames_skipped == 30


def test_default_bundle_end_to_end(default_bundle, face_jpegs, blank_jpeg):
    """The real default bundle (real MTCNN, InceptionResnetV1, MiniLM; built once per session by the
    conftest fixture, so it runs on a fresh machine too): faces found in real-photo scenes,
    text-only fallback in an empty room, worker and no-worker agree."""
    bundle = default_bundle
    answers = []
    for worker in (True, False):
        with Engine.from_bundle(bundle, opts(worker=worker, vision_stride="off")) as eng:
            for i, data in enumerate(face_jpegs[:4]):
                eng.push_frame(data, i / FPS, i)
            for i in range(2):
                eng.push_frame(blank_jpeg, 1.0 + i / FPS, 10 + i)
            eng.wait_idle(60.0)
            r = eng.on_turn("I can't believe it, that's amazing!", 0.0, 0.2)
            empty = eng.on_turn("Hello?", 0.9, 1.1)
            assert r.used_faces and r.face_frames == 4
            assert not empty.used_faces and empty.frames_in_window == 2
            answers.append(r.probabilities)
    assert answers[0] == pytest.approx(answers[1], abs=1e-4)


def test_segment_neutral_anchor_reuses_streamed_encodings(face_bundle, face_jpegs):
    """A gap of face frames between the previous turn and this one: "window" re-encodes the
    turn's faces at its end, "segment" takes the listening face as neutral and reuses them all."""
    stats = {}
    for anchor in ("window", "segment"):
        with Engine.from_bundle(face_bundle, opts(neutral_anchor=anchor, vision_stride="off")) as eng:
            eng.on_turn("Hello!", 0.0, 0.01, from_robot=True)
            for i in range(8):  # the person listens for 2 frames, then speaks for 6
                eng.push_frame(face_jpegs[i % len(face_jpegs)], 0.04 + i / FPS, i)
            assert eng.wait_idle()
            r = eng.on_turn("hi there", 0.04 + 2 / FPS, 0.04 + 7 / FPS)
            assert r.face_frames == 6
            stats[anchor] = (eng.stats(), r)
    window, segment = stats["window"][0], stats["segment"][0]
    assert window.faces_encoded_tail == 6 and window.faces_reused == 0
    assert segment.faces_encoded_tail == 0 and segment.faces_reused == 6
    assert NoteCode.SEGMENT_NEUTRAL in [n.code for n in stats["segment"][1].notes]
    with pytest.raises(ValueError):
        EngineOptions.of(neutral_anchor="first")
