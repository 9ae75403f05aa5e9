"""A small recorded session for the labelling tests, written by the real SessionRecorder (frames
"all"): 10 JPEG frames 0.1 s apart and six turns, the robot's 1 and 3, the humans' 2, 4, 5, 6;
turn 2 used a face in frame 1 and turn 4 one in frame 4."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from ugotme.runtime.results import StageTimings, TurnResult, UsedFace
from ugotme.server.observers import FrameReceived, TurnAnswered
from ugotme.server.recorder import RecordOptions, SessionRecorder
from ugotme.server.recording_reader import session_dirs

BUNDLE = {"name": "test", "version": "0", "sha256": "0" * 64}
LABELS = ("neutral", "surprise", "fear", "sadness", "joy", "disgust", "anger")
# (turn id, text, from_robot, window)
TURNS = [(1, "Hello, how was your day?", True, None), (2, "I got the job!", False, (0.0, 0.3)),
         (3, "Really?", True, None), (4, "Yes, I start on Monday.", False, (0.3, 0.6)),
         (5, "I am a bit scared though.", False, (0.6, 0.9)), (6, "Anyway.", False, (0.9, 1.0))]
HUMAN = [t[0] for t in TURNS if not t[2]]
FACES = {2: UsedFace(1, 0.1, (20.0, 16.0, 70.0, 76.0), 0.99), 4: UsedFace(4, 0.4, (60.0, 20.0, 110.0, 80.0), 0.97)}


def jpeg(i: int, size: tuple[int, int] = (160, 120)) -> bytes:
    """A distinct small JPEG: a grey gradient with a bright square that moves with ``i``."""
    w, h = size
    img = np.tile(np.linspace(40, 200, w, dtype=np.uint8), (h, 1))
    img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    cv2.rectangle(img, (10 + 8 * i, 30), (40 + 8 * i, 60), (255, 255, 255), -1)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def answer(turn_id: int, text: str, robot: bool, window) -> TurnAnswered:
    face = FACES.get(turn_id)
    result = TurnResult(turn_id=turn_id, emotion=None if robot else "joy",
                        probabilities={} if robot else {k: (0.4 if k == "joy" else 0.1) for k in LABELS},
                        expression=None if robot else "Chat Expressions.dir/Chat_G2_Happy_1.project",
                        used_faces=face is not None, face_frames=int(face is not None), frames_in_window=3,
                        frames_skipped=0, from_robot=robot, bundle_version="0", untrained_components=[],
                        timings=StageTimings(total_ms=5.0), faces_used=[face] if face else [], window=window)
    now = time.time()
    return TurnAnswered(text, None if robot else "Ann", robot, None, window[1] if window else 0.0, None, None,
                        result, now - 0.01, now)


def record_session(root: Path) -> Path:
    """Record the session under ``root``; returns its folder."""
    rec = SessionRecorder(RecordOptions(root, frames="all"), {"server": "ugotme test"}, BUNDLE)
    for i in range(10):
        rec.on_frame(FrameReceived(i, round(0.1 * i, 3), "jpeg", None, None, jpeg(i), time.time()))
    for turn in TURNS:
        rec.on_turn(answer(*turn))
    rec.close()
    (session,) = session_dirs(root)
    return session
