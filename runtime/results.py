"""Result records the runtime hands out (Engine, detector): plain dataclasses; a TurnResult's
notes are codes (``notes.Note``), rendered as text by ``TurnResult.as_record``."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Optional

from ugotme.runtime.notes import Note


@dataclass
class FaceBox:
    """One detected face in full-frame pixel coordinates."""

    box: tuple[float, float, float, float]  # x1, y1, x2, y2
    score: float
    landmarks: tuple[tuple[float, float], ...]  # 5 points (eyes, nose, mouth corners), x, y


@dataclass
class Detection:
    """All faces of one frame and the index of the active speaker's face (None: no candidate)."""

    faces: list[FaceBox]
    active: Optional[int]
    width: int
    height: int


@dataclass(frozen=True)
class UsedFace:
    """One face a turn selected from its window: the frame's stamp and seq, box and score."""

    seq: int
    timestamp: float  # the frame's stamp (frame clock, s)
    box: tuple[float, float, float, float]  # x1, y1, x2, y2, full-frame pixels
    score: float


@dataclass
class StageTimings:
    """Milliseconds spent per stage for one turn (turn path only unless named vision_*)."""

    vision_wait_ms: float = 0.0  # waiting for the streaming worker to finish this turn's frames
    vision_tail_ms: float = 0.0  # frames detected/encoded at the end of the turn (not streamed)
    tokenize_ms: float = 0.0
    text_encoder_ms: float = 0.0
    fusion_ms: float = 0.0
    policy_ms: float = 0.0
    total_ms: float = 0.0


@dataclass
class TurnResult:
    """The answer to one dialogue turn."""

    turn_id: int
    emotion: Optional[str]  # None for the robot's own turns (no inference)
    probabilities: dict[str, float]  # label -> probability (empty for robot turns)
    expression: Optional[str]  # the robot animation to play (parallel empathy)
    used_faces: bool  # False: answered from text alone (no face in the turn's frames)
    face_frames: int  # frames whose face embedding entered the fusion
    frames_in_window: int  # frames buffered between the turn's start and end
    frames_skipped: int  # frames in the window not used (stride under load, beyond max frames)
    from_robot: bool
    bundle_version: str
    untrained_components: list[str]
    timings: StageTimings = field(default_factory=StageTimings)
    notes: list[Note] = field(default_factory=list)  # fallbacks taken: codes (str(note): the words)
    frames_failed: int = 0  # window frames unusable: corrupt JPEG, overwritten before processing
    faces_used: list[UsedFace] = field(default_factory=list)  # the speaker faces selected, in stamp order
    window: Optional[tuple[float, float]] = None  # the frames' window (start, end) s; None: robot turns

    def as_record(self) -> dict[str, Any]:
        """Plain data (JSON-ready): the notes as text, their codes beside them in ``note_codes``."""
        record = dataclasses.asdict(self)
        record["notes"] = [str(n) for n in self.notes]
        record["note_codes"] = [n.code.value for n in self.notes]
        return record
