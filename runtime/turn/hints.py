"""Utterance-start hints: when the next human utterance began, as far as the engine knows.

``begin_utterance`` posts an explicit hint (the robot's VAD); every turn's end posts an implicit one
(a follow-on utterance usually starts as the previous turn ends). ``HintBoard`` owns the latest hint
and whether the vision worker has yet to re-anchor its speculation on it; a turn asks it whether
its start matches.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Container, Optional

from ugotme.runtime.notes import Note, NoteCode

__all__ = ["UtteranceHint", "HintMatch", "HintBoard"]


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

    def notes(self, asked_start: float, registered: Container[str]) -> list[Note]:
        """Notes on the match: the start moved, and a named person without a neutral face."""
        notes = []
        if self.hint is not None and asked_start != self.start:
            code = NoteCode.START_MOVED_TO_HINT if self.hinted else NoteCode.START_MOVED_TO_PREVIOUS_END
            notes.append(Note(code, {"ms": (asked_start - self.start) * 1e3}))
        if self.person_id is not None and self.person_id not in registered:
            notes.append(Note(NoteCode.NO_NEUTRAL_FOR_PERSON, {"person_id": self.person_id}))
        return notes


class HintBoard:
    """The latest hint and whether the worker has applied it. Thread-safe; never held long."""

    def __init__(self, tolerance: float) -> None:
        self.tolerance = float(tolerance)
        self._lock = threading.Lock()
        self._hint: Optional[UtteranceHint] = None
        self._unapplied = threading.Event()
        self.posted = 0  # begin_utterance hints
        self.used = 0  # human turns that matched an explicit hint
        self.follow_ons = 0  # human turns that matched the previous turn's end

    def post(self, hint: UtteranceHint) -> None:
        """A new hint replaces the previous one; the worker re-anchors before its next frame."""
        with self._lock:
            self._hint = hint
            self.posted += int(hint.explicit)
        self._unapplied.set()

    def match(self, start: float, person_id: Optional[str]) -> HintMatch:
        """The turn's start snapped to the latest hint when within ``tolerance`` (and the hint's
        person when the turn names none)."""
        with self._lock:
            hint = self._hint
        if hint is None or abs(start - hint.start) > self.tolerance:
            return HintMatch(start, person_id, None)
        return HintMatch(hint.start, person_id if person_id is not None else hint.person_id, hint)

    def count(self, match: HintMatch) -> None:
        """Count a human turn's match (hints used, follow-on turns)."""
        with self._lock:
            self.used += int(match.hinted)
            self.follow_ons += int(match.follow_on)

    def end_turn(self, end: float) -> None:
        """After any turn: a hint at/before its end belonged to it (or is stale) and the end becomes
        the implicit hint; a later hint is for the next utterance and is kept. Either is applied
        again after the worker's stream reset."""
        with self._lock:
            if self._hint is None or self._hint.start <= end:
                self._hint = UtteranceHint(end, None, explicit=False)
        self._unapplied.set()

    def mark_unapplied(self) -> None:
        """The worker's speculation was reset: the current hint must be applied again."""
        self._unapplied.set()

    def take_unapplied(self) -> Optional[UtteranceHint]:
        """(Worker.) The hint to apply now, or None when there is nothing new to apply."""
        if not self._unapplied.is_set():
            return None
        self._unapplied.clear()
        with self._lock:
            return self._hint

    @property
    def unapplied(self) -> bool:
        return self._unapplied.is_set()
