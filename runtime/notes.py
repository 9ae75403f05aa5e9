"""Notes on a turn's answer: what the engine did differently from the plain path, as codes.

A ``Note`` is a code (``NoteCode``, stable: tests and programs compare codes) with the values its
message needs; ``str(note)`` renders the English text replies carry.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

__all__ = ["Note", "NoteCode"]


class NoteCode(enum.Enum):
    """Why a turn's answer differs from the plain path (the value is the code on the wire)."""

    ROBOT_TURN = "robot_turn"
    START_MOVED_TO_HINT = "start_moved_to_hint"
    START_MOVED_TO_PREVIOUS_END = "start_moved_to_previous_end"
    NO_NEUTRAL_FOR_PERSON = "no_neutral_for_person"
    NO_FRAMES = "no_frames"
    NO_SPEAKER_FACE = "no_speaker_face"
    FACES_NOT_USED = "faces_not_used"
    TAIL_FRAMES_SKIPPED = "tail_frames_skipped"
    TRACK_REACQUIRED = "track_reacquired"
    TAIL_FACES_LIMITED = "tail_faces_limited"
    SEGMENT_NEUTRAL = "segment_neutral"
    SPECULATIVE_TEXT = "speculative_text"
    INT8_FALLBACK = "int8_fallback"


_TEXT: dict[NoteCode, str] = {
    NoteCode.ROBOT_TURN: "robot turn: added to the dialogue context, no inference",
    NoteCode.START_MOVED_TO_HINT: "turn start moved {ms:+.0f} ms to the utterance hint (hint_tolerance)",
    NoteCode.START_MOVED_TO_PREVIOUS_END: "turn start moved {ms:+.0f} ms to the previous turn end "
                                          "(hint_tolerance)",
    NoteCode.NO_NEUTRAL_FOR_PERSON: "person {person_id!r} has no registered neutral face: first face used",
    NoteCode.NO_FRAMES: "no frames in the turn's time window: answered from text alone",
    NoteCode.NO_SPEAKER_FACE: "no speaker face in the turn's frames: answered from text alone",
    NoteCode.FACES_NOT_USED: "{faces} speaker faces found but not used (use_faces={use_faces!r}, face "
                             "encoder {encoder}): answered from text alone",
    NoteCode.TAIL_FRAMES_SKIPPED: "{frames} frames the worker had not reached were skipped",
    NoteCode.TRACK_REACQUIRED: "speaker track re-acquired {switches} time(s) in the window",
    NoteCode.TAIL_FACES_LIMITED: "{needed} faces needed encoding at the turn's end (> tail_max_faces "
                                 "{limit}): {used} of them, spread over the turn, were used",
    NoteCode.SEGMENT_NEUTRAL: "neutral face: the speaker's first face since the previous turn (segment)",
    NoteCode.SPECULATIVE_TEXT: "text encoded from an interim transcript while the person spoke (same prompt)",
    NoteCode.INT8_FALLBACK: "int8 graphs failed their self-check on this CPU, fp32 runs instead: {graphs}",
}


@dataclass(frozen=True)
class Note:
    """One note: its code and the values of its message."""

    code: NoteCode
    values: dict[str, Any] = field(default_factory=dict)

    def __str__(self) -> str:
        return _TEXT[self.code].format(**self.values)
