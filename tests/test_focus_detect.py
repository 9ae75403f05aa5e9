"""Focus detection (MTCNN in the tracked speaker's region), the follow-on turn (a turn starting as
the previous one ended reuses the worker's encodings) and the no-encoding path (faces not fed to
the fusion are detected and counted, never encoded), with the real MTCNN graphs on the composed
astronaut scene."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

pytest.importorskip("onnx")  # the stub bundle is written with onnx (not torch)

from stubs.make_stub_bundle import make_stub_bundle
from test_engine import FPS, jpeg, opts
from ugotme.runtime.vision import boxes as bx
from ugotme.runtime.engine import Engine, EngineOptions
from ugotme.runtime.notes import NoteCode
from ugotme.runtime.bundle.manifest import DetectorConfig, FacePreprocess
from ugotme.runtime.vision.mtcnn import FaceDetector
from ugotme.runtime.vision.face_speculation import focus_region
from vision_scenes import MTCNN_ROLES, mtcnn_dir, mtcnn_sessions, speaker_scene  # noqa: F401 (fixture)


@pytest.fixture(scope="module")
def detector(mtcnn_dir):
    return FaceDetector(*mtcnn_sessions(mtcnn_dir), DetectorConfig())


@pytest.fixture(scope="module")
def scene_bgr() -> np.ndarray:
    img, _ = speaker_scene()  # 1280x720: the speaker centred, two distractor heads at the sides
    return np.ascontiguousarray(img[:, :, ::-1])


@pytest.fixture(scope="module")
def face_bundle(tmp_path_factory, mtcnn_dir):
    files = {role: mtcnn_dir / f"{role}.onnx" for role in MTCNN_ROLES}
    return make_stub_bundle(tmp_path_factory.mktemp("focus"), mtcnn_files=files, max_frames=100)


@pytest.fixture(scope="module")
def moving_jpegs() -> list[bytes]:
    """Twelve 640x360 frames of the scene, the whole picture drifting 2 px a frame."""
    img, _ = speaker_scene()
    small = cv2.resize(img, (640, 360), interpolation=cv2.INTER_AREA)
    return [jpeg(np.roll(small, 2 * i, axis=1)) for i in range(12)]


def centre_face(faces, width):
    return min(faces, key=lambda f: abs((f.box[0] + f.box[2]) / 2 - width / 2))


def test_focus_region_is_three_widths_around_the_box():
    region, min_face = focus_region((100.0, 200.0, 180.0, 300.0), min_size=40)
    assert region == pytest.approx((-10.0, 100.0, 290.0, 400.0))  # side 100 (the taller), centred
    assert min_face == pytest.approx(56.0)  # 0.7 of the shorter side (80), above the track's minimum (40)
    _, min_face = focus_region((0.0, 0.0, 200.0, 200.0), min_size=40)
    assert min_face == pytest.approx(140.0)


def test_region_detection_finds_the_speaker_only(detector, scene_bgr):
    whole = detector.detect(scene_bgr, "BGR")
    assert len(whole) == 3  # the speaker and two distractors
    speaker = centre_face(whole, scene_bgr.shape[1])
    region, min_face = focus_region(speaker.box, FacePreprocess.min_size)
    found = detector.detect_region(scene_bgr, region, min_face, "BGR")
    assert len(found) == 1  # the distractors lie outside the region
    iou = bx.iou_matrix(np.array([speaker.box]), np.array([found[0].box]))[0, 0]
    assert iou > 0.85 and found[0].score > 0.95
    # landmarks in full-frame coordinates, near the whole-frame ones
    assert np.abs(np.array(found[0].landmarks) - np.array(speaker.landmarks)).max() < 8.0


def test_region_detection_edges(detector, scene_bgr):
    assert detector.detect_region(scene_bgr, (-500.0, -500.0, -10.0, -10.0), 40, "BGR") == []
    assert detector.detect_region(scene_bgr, (0.0, 0.0, 200.0, 150.0), 40, "BGR") == []  # background only
    with pytest.raises(ValueError):
        detector.detect_region(scene_bgr, (0.0, 0.0, 100.0, 100.0), 0.0, "BGR")


def test_refine_follows_the_speaker_on_its_last_box(detector, scene_bgr):
    """O-Net alone, fed each frame the box it found in the previous one, stays on the speaker
    as the whole-frame cascade sees it (the picture drifting 4 px a frame)."""
    speaker = centre_face(detector.detect(scene_bgr, "BGR"), scene_bgr.shape[1])
    box = speaker.box
    for i in range(1, 13):
        frame = np.ascontiguousarray(np.roll(scene_bgr, 4 * i, axis=1))
        found = detector.refine(frame, box, "BGR")
        assert found is not None and found.score > 0.95
        whole = centre_face(detector.detect(frame, "BGR"), frame.shape[1])
        assert bx.iou_matrix(np.array([whole.box]), np.array([found.box]))[0, 0] > 0.85
        assert np.abs(np.array(found.landmarks) - np.array(whole.landmarks)).max() < 8.0
        box = found.box
    # the same answer for RGB frames; nothing where there is no face
    rgb = detector.refine(np.ascontiguousarray(scene_bgr[:, :, ::-1]), speaker.box, "RGB")
    bgr = detector.refine(scene_bgr, speaker.box, "BGR")
    assert rgb is not None and bgr is not None and rgb.box == pytest.approx(bgr.box, abs=1e-3)
    assert detector.refine(scene_bgr, (0.0, 0.0, 120.0, 120.0), "BGR") is None  # background
    assert detector.refine(scene_bgr, (-900.0, -900.0, -800.0, -800.0), "BGR") is None  # outside
    for bad in ((10.0, 10.0, 10.0, 50.0), (0.0, 0.0, float("nan"), 5.0)):
        with pytest.raises(ValueError):
            detector.refine(scene_bgr, bad, "BGR")
    with pytest.raises(ValueError):
        detector.refine(scene_bgr, speaker.box, "BRG")


def stream(eng: Engine, frames: list[bytes], t0: float = 0.0, seq0: int = 0) -> float:
    for i, f in enumerate(frames):
        eng.push_frame(f, t0 + i / FPS, seq0 + i)
    assert eng.wait_idle()
    return t0 + (len(frames) - 1) / FPS


@pytest.mark.parametrize("refine", [True, False])
def test_worker_focuses_between_whole_frames(face_bundle, moving_jpegs, refine):
    with Engine.from_bundle(face_bundle, opts(vision_stride="off", focus_every=4, focus_refine=refine)) as eng:
        end = stream(eng, moving_jpegs)
        focused = eng.stats().frames_focused
        r = eng.on_turn("It was great!", 0.0, end)
    # frame 0 acquires the speaker on the whole frame; then 3 focused frames per whole one
    assert focused == 9
    assert r.used_faces and r.face_frames == 12 and r.frames_failed == 0
    with Engine.from_bundle(face_bundle, opts(worker=False)) as eng:
        stream(eng, moving_jpegs)
        ref = eng.on_turn("It was great!", 0.0, end)
    assert ref.face_frames == 12 and ref.emotion in ref.probabilities
    # the same face in every frame, its box a few px from the whole-frame cascade's
    assert [f.seq for f in r.faces_used] == [f.seq for f in ref.faces_used]
    got, want = np.array([f.box for f in r.faces_used]), np.array([f.box for f in ref.faces_used])
    assert np.diag(bx.iou_matrix(got, want)).min() > 0.8
    side = float(np.mean(want[:, 2] - want[:, 0]))
    assert np.abs((got - want).mean(axis=0)).max() < 0.05 * side  # no drift along the chain of refinements
    if not refine:  # region boxes jitter around the cascade's: the stub fusion's answer stays close
        for lab, p in ref.probabilities.items():
            assert r.probabilities[lab] == pytest.approx(p, abs=0.05)


def test_focused_frames_are_refined_unless_told_or_missed(face_bundle, moving_jpegs, monkeypatch):
    def counts(**kw):
        with Engine.from_bundle(face_bundle, opts(vision_stride="off", focus_every=4, **kw)) as eng:
            end = stream(eng, moving_jpegs)
            s = eng.stats()
            r = eng.on_turn("It was great!", 0.0, end)
        assert r.face_frames == 12 and r.frames_failed == 0
        return s.frames_focused, s.frames_refined

    assert counts() == (9, 9)  # every focused frame found by O-Net on the last box
    assert counts(focus_refine=False) == (9, 0)  # the region searched instead
    monkeypatch.setattr(FaceDetector, "refine", lambda self, image, box, order="BGR": None)
    assert counts() == (9, 0)  # O-Net misses: the region is searched, the speaker still found


def test_focus_off_detects_every_frame_whole(face_bundle, moving_jpegs):
    with Engine.from_bundle(face_bundle, opts(vision_stride="off", focus_every=0)) as eng:
        stream(eng, moving_jpegs)
        assert eng.stats().frames_focused == 0
    with pytest.raises(ValueError):
        EngineOptions.of(focus_every=-1)


def test_a_follow_on_turn_reuses_the_streamed_encodings(face_bundle, moving_jpegs):
    """The person speaks right after the robot's turn: its end is the implicit hint."""
    def dialogue(**kw):
        with Engine.from_bundle(face_bundle, opts(**kw)) as eng:
            eng.on_turn("How was your day?", 0.0, 0.5, from_robot=True)
            end = stream(eng, moving_jpegs, t0=0.5 + 2 / FPS)
            # the ASR's start is 20 ms after the robot's end: within hint_tolerance
            return eng.on_turn("It was great!", 0.52, end), eng.stats()

    r, s = dialogue(vision_stride="off")
    ref, _ = dialogue(worker=False)
    assert s.follow_on_turns == 1 and s.hints_used == 0
    assert s.faces_encoded_tail == 0 and s.faces_reused == 12 == r.face_frames == s.faces_encoded_stream
    assert NoteCode.START_MOVED_TO_PREVIOUS_END in [n.code for n in r.notes]
    for lab, p in ref.probabilities.items():
        assert r.probabilities[lab] == pytest.approx(p, abs=1e-5)


def test_a_late_start_is_not_a_follow_on_turn(face_bundle, moving_jpegs):
    with Engine.from_bundle(face_bundle, opts(vision_stride="off")) as eng:
        eng.on_turn("How was your day?", 0.0, 0.5, from_robot=True)
        end = stream(eng, moving_jpegs, t0=0.5 + 2 / FPS)
        r = eng.on_turn("It was great!", 0.5 + 4.5 / FPS, end)  # began 3 frames in (frame 3 of 12)
        s = eng.stats()
    assert s.follow_on_turns == 0 and r.face_frames == 9 and s.faces_encoded_tail == 9


def test_faces_not_fused_are_counted_but_never_encoded(face_bundle, moving_jpegs):
    with Engine.from_bundle(face_bundle, opts(vision_stride="off", use_faces="never")) as eng:
        end = stream(eng, moving_jpegs)
        r = eng.on_turn("It was great!", 0.0, end)
        s = eng.stats()
    assert not r.used_faces and r.face_frames == 0
    assert s.faces_encoded_stream == s.faces_reused == s.faces_encoded_tail == 0 and s.faces_found == 12
    assert any(n.code is NoteCode.FACES_NOT_USED and n.values["faces"] == 12 for n in r.notes)


def test_the_worker_encodes_no_more_faces_than_first_selection_uses(face_bundle, moving_jpegs):
    with Engine.from_bundle(face_bundle, opts(vision_stride="off", max_frames=3)) as eng:
        end = stream(eng, moving_jpegs)
        r = eng.on_turn("It was great!", 0.0, end)
        s = eng.stats()
    assert r.face_frames == 3 and r.frames_skipped == 9
    assert s.faces_encoded_stream == 3 and s.faces_reused == 3 and s.faces_encoded_tail == 0


def test_an_unused_face_encoder_is_not_loaded(face_bundle):
    from ugotme.runtime.bundle.loader import open_bundle
    from ugotme.runtime.errors import UGotMeError
    from ugotme.runtime.bundle.manifest import GRAPH_ROLES, ROLE_FACE

    with Engine.from_bundle(face_bundle, opts(use_faces="never")) as eng:
        assert ROLE_FACE not in eng.loaded_graphs and len(eng.loaded_graphs) == len(GRAPH_ROLES) - 1
    with Engine.from_bundle(face_bundle, opts(use_faces="auto")) as eng:  # the stub's is untrained
        assert ROLE_FACE not in eng.loaded_graphs
    with Engine.from_bundle(face_bundle, opts(use_faces="always")) as eng:
        assert ROLE_FACE in eng.loaded_graphs
    bundle = open_bundle(face_bundle, skip_roles=(ROLE_FACE,))
    with pytest.raises(UGotMeError, match="face encoder"):
        Engine(bundle, opts(use_faces="always"))
