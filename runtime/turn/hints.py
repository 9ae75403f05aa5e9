"""Utterance-start hints: when the next human utterance began, as far as the engine knows.

``begin_utterance`` posts an explicit hint (the robot's VAD); every turn's end posts an implicit one
(a follow-on utterance usually starts as the previous turn ends). The dialogue state
(``turn.dialogue``) owns the latest hint; a turn's start is matched against it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from ugotme.runtime.notes import Note, NoteCode

__all__ = ["UtteranceHint", "HintMatch"]


@dataclass(frozen=True)
class UtteranceHint:
    """An utterance started at ``start`` (frame clock, s); ``explicit``: from begin_utterance, not
    a previous turn's end."""

    start: float
    person_id: Optional[str] = None
    explicit: bool = True


@dataclass(frozen=True)
class HintMatch:
    """A turn's start after matching it against the latest hint (``hint`` None: none matched)."""

    start: float
    person_id: Optional[str]
    hint: Optional[UtteranceHint]

    @property
    def hinted(self) -> bool:
        """The turn matched an explicit begin_utterance hint."""
        return self.hint is not None and self.hint.explicit

    @property
    def follow_on(self) -> bool:
        """The turn matched the previous turn's end."""
        return self.hint is not None and not self.hint.explicit

    def notes(self, asked_start: float, neutral_registered: bool) -> list[Note]:
        """Notes on the match: the start moved, and a named person without a neutral face
        (``neutral_registered``: the matched person has one)."""
        notes = []
        if self.hint is not None and asked_start != self.start:
            code = NoteCode.START_MOVED_TO_HINT if self.hinted else NoteCode.START_MOVED_TO_PREVIOUS_END
            notes.append(Note(code, {"ms": (asked_start - self.start) * 1e3}))
        if self.person_id is not None and not neutral_registered:
            notes.append(Note(NoteCode.NO_NEUTRAL_FOR_PERSON, {"person_id": self.person_id}))
        return notes
