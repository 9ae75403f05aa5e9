"""Active-speaker choice and tracking (runtime/vision/active_speaker.py).

Synthetic FaceBoxes pin the rule down; real scenes composed from the astronaut photo check it
end to end through the detector (those need torch to export the MTCNN graphs once).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from ugotme.runtime.vision.active_speaker import SpeakerTrack, TrackOptions, candidate_indices, choose_active
from ugotme.runtime.bundle.manifest import DetectorConfig, FacePreprocess
from ugotme.runtime.results import FaceBox

sys.path.insert(0, str(Path(__file__).parent))
from vision_scenes import (SCENE_W, canvas, head_rgb, mtcnn_dir, mtcnn_sessions, paste,  # noqa: F401
                           scaled_head, speaker_scene)

W = 1280
_LM = ((0.0, 0.0),) * 5


def face(cx: float, cy: float = 300.0, side: float = 100.0, score: float = 0.99) -> FaceBox:
    return FaceBox((cx - side / 2, cy - side / 2, cx + side / 2, cy + side / 2), score, _LM)


def test_centred_face_wins_over_larger_and_more_confident():
    faces = [face(150, side=300, score=0.99999), face(660, side=80, score=0.95), face(1100, side=200, score=0.9999)]
    assert choose_active(faces, W) == 1
    # the reference server's choice (highest confidence) would have been a side face
    assert max(range(3), key=lambda i: faces[i].score) != 1


def test_thresholds_exclude_small_or_doubtful_faces():
    cfg = FacePreprocess()
    tiny = face(640, side=cfg.min_size - 1, score=0.999)
    doubtful = face(650, side=150, score=cfg.min_confidence - 0.01)
    ok = face(900, side=cfg.min_size, score=cfg.min_confidence)
    assert candidate_indices([tiny, doubtful, ok]) == [2]
    assert choose_active([tiny, doubtful, ok], W) == 2
    assert choose_active([tiny, doubtful], W) is None
    assert choose_active([], W) is None
    assert choose_active([tiny], W, min_size=10) == 0
    # shorter side counts: a tall thin box is too narrow
    thin = FaceBox((600, 100, 600 + cfg.min_size - 1, 400), 0.999, _LM)
    assert choose_active([thin], W) is None


def test_ties_prefer_the_higher_score_then_the_first():
    assert choose_active([face(600, score=0.95), face(680, score=0.97)], W) == 1
    assert choose_active([face(600, score=0.97), face(680, score=0.97)], W) == 0
    with pytest.raises(ValueError):
        choose_active([face(600)], 0)


def _crossing_sequence(n=20):
    """The speaker a little right of centre, drifting slowly; a passer-by walking from the left
    edge to the right edge through the image centre (nearer the centre than the speaker midway)."""
    frames = []
    for k in range(n):
        speaker = face(720 + 2 * k, cy=300, side=160, score=0.99)
        passer = face(100 + k * 1080 / (n - 1), cy=560, side=140, score=0.9999)
        frames.append([passer, speaker] if k % 2 else [speaker, passer])
    return frames


def test_track_keeps_the_speaker_while_a_distractor_crosses():
    frames = _crossing_sequence()
    track = SpeakerTrack()
    picked = [track.update(f, W) for f in frames]
    speaker_x = [(f[p].box[0] + f[p].box[2]) / 2 for f, p in zip(frames, picked)]
    assert speaker_x == [720 + 2 * k for k in range(len(frames))]
    assert track.switches == 0
    # without tracking, the x-centre rule alone jumps to the passer-by while it is central
    naive = [choose_active(f, W) for f in frames]
    assert any(f[i].box[3] > 500 for f, i in zip(frames, naive))


def test_lost_track_waits_then_reacquires():
    opts = TrackOptions(max_lost_frames=3)
    track = SpeakerTrack(opts)
    assert track.update([face(640)], W) == 0
    other = [face(200, side=120)]  # the speaker left; someone else, far away, is visible
    assert [track.update(other, W) for _ in range(3)] == [None, None, None]
    assert track.lost_frames == 3
    assert track.update(other, W) == 0 and track.switches == 1
    assert track.update([face(210, side=120), face(640)], W) == 0  # now follows the new person
    track.reset()
    assert track.box is None and track.update([face(210, side=120), face(640)], W) == 1


def test_track_survives_a_missed_detection():
    track = SpeakerTrack()
    seq = [[face(650)], [], [face(300, score=0.999)], [face(655), face(300, score=0.999)]]
    assert [track.update(f, W) for f in seq] == [0, None, None, 0]
    with pytest.raises(ValueError):
        TrackOptions(iou_threshold=0.0)
    with pytest.raises(ValueError):
        TrackOptions(max_lost_frames=-1)
    opts = TrackOptions.from_config(FacePreprocess(min_size=10), iou_threshold=0.5)
    assert (opts.min_size, opts.iou_threshold, opts.min_confidence) == (10, 0.5, FacePreprocess().min_confidence)


# --- real scenes through the detector ---------------------------------------------------------


@pytest.fixture(scope="module")
def detector(mtcnn_dir):
    from ugotme.runtime.vision.mtcnn import FaceDetector

    return FaceDetector(*mtcnn_sessions(mtcnn_dir), DetectorConfig())


@pytest.mark.parametrize("sides", [(0.6, 1.5), (1.5, 0.6), (0.45, 1.3)])
def test_real_scene_centre_face_is_active(detector, sides):
    rgb, centre = speaker_scene(sides)
    faces = detector.detect(rgb, "RGB")
    assert len(faces) == 3
    active = choose_active(faces, rgb.shape[1])
    a = faces[active]
    assert centre[0] <= (a.box[0] + a.box[2]) / 2 <= centre[2]
    largest = max(faces, key=lambda f: (f.box[2] - f.box[0]))
    assert largest is not a  # a side face is larger, and still not chosen


def test_real_frames_track_speaker_while_distractor_crosses(detector):
    head = head_rgb()
    passer = scaled_head(0.8)
    frames, regions = [], []
    for k in range(6):
        img = canvas()
        regions.append(paste(img, head, 660 + 4 * k, 40 + k))  # speaker right of centre, drifting
        paste(img, passer, 60 + k * 200, 470)  # passer-by crossing the bottom of the frame
        frames.append(img)
    track = SpeakerTrack()
    naive_hits = 0
    for img, region in zip(frames, regions):
        faces = detector.detect(img, "RGB")
        assert len(faces) == 2
        picked = track.update(faces, SCENE_W)
        assert picked is not None
        assert region[0] <= (faces[picked].box[0] + faces[picked].box[2]) / 2 <= region[2]
        naive = faces[choose_active(faces, SCENE_W)]
        naive_hits += not (region[0] <= (naive.box[0] + naive.box[2]) / 2 <= region[2])
    assert naive_hits >= 1  # the crossing really passes nearer the centre than the speaker
    assert track.switches == 0


def test_real_no_face_frame_is_none(detector):
    track = SpeakerTrack()
    img = canvas()
    faces = detector.detect(img, "RGB")
    assert faces == [] and choose_active(faces, img.shape[1]) is None and track.update(faces, SCENE_W) is None

