"""The dialogue state: the context of past turns, the utterance hints, the registered neutral faces
and whether the utterance being spoken has had a partial transcript — under one lock.

Readers on other threads (the vision worker, the speculation thread) take an immutable
``DialogueView``. Every turn ends through ``end_turn``, robot or human: the turn joins the
context, the previous turn's end becomes the implicit hint for the next utterance, and the epoch
moves, which tells the worker to restart its speculation before its next unit of work.
"""

from __future__ import annotations

import dataclasses
import threading
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from ugotme.runtime.scheduling.probe import Probe, no_probe
from ugotme.runtime.text.prompt import DialogueContext, Turn
from ugotme.runtime.turn.hints import HintMatch, UtteranceHint

__all__ = ["DialogueCounters", "DialogueState", "DialogueView"]


@dataclass(frozen=True)
class DialogueView:
    """The dialogue as one moment saw it (immutable; safe on any thread)."""

    context: tuple[Turn, ...]  # the previous turns, oldest first
    version: int  # moves on every change the worker acts on (epoch, hint, partial)
    epoch: int  # moves at every turn end and reset: the worker restarts its speculation
    hint: Optional[UtteranceHint]  # where the next utterance starts, as far as is known
    hint_neutral: Optional[np.ndarray]  # the hint's person's registered neutral face (3, S, S), if any
    turn_near: bool  # a partial transcript came for the utterance being spoken


@dataclass
class DialogueCounters:
    """Hint counts since start-up."""

    utterance_hints: int = 0  # begin_utterance calls
    hints_used: int = 0  # human turns that matched an explicit hint
    follow_on_turns: int = 0  # human turns that matched the previous turn's end


class DialogueState:
    """Owns the context, hints, neutral faces and the partial flag (see the module docstring).

    ``on_change`` is called (outside the lock) after each change a reader must not miss: the
    assembly hands it the frame ring's wake-up, so an idle worker applies a hint at once."""

    def __init__(self, context_turns: int, hint_tolerance: float, on_change: Callable[[], None] = lambda: None,
                 probe: Probe = no_probe) -> None:
        self._lock = threading.Lock()
        self._context = DialogueContext(context_turns)
        self._tolerance = float(hint_tolerance)
        self._hint: Optional[UtteranceHint] = None
        self._neutral: dict[str, np.ndarray] = {}
        self._turn_near = False
        self._epoch = 0
        self._version = 0
        self._counters = DialogueCounters()
        self._on_change = on_change
        self._probe = probe

    @property
    def version(self) -> int:
        """The current version (an int read without the lock: the worker's wake-up test)."""
        return self._version

    def view(self) -> DialogueView:
        self._probe("dialogue")
        with self._lock:
            hint = self._hint
            neutral = self._neutral.get(hint.person_id) if hint is not None and hint.person_id else None
            return DialogueView(tuple(self._context.turns), self._version, self._epoch, hint, neutral,
                                self._turn_near)

    def context(self) -> tuple[Turn, ...]:
        """The previous turns, oldest first (a copy)."""
        with self._lock:
            return tuple(self._context.turns)

    def counters(self) -> DialogueCounters:
        with self._lock:
            return dataclasses.replace(self._counters)

    # --- changes --------------------------------------------------------------------------
    def begin_utterance(self, hint: UtteranceHint) -> None:
        """An explicit hint replaces the previous one; the worker re-anchors before its next unit."""
        self._change(lambda: self._post_hint(hint))

    def partial_seen(self) -> None:
        """A partial transcript came: the worker encodes each crop as it comes until the turn ends."""
        with self._lock:
            if self._turn_near:
                return
        self._change(self._near)

    def end_turn(self, turn: Turn, end: float, match: Optional[HintMatch] = None) -> None:
        """Any answered turn, robot (``match`` None) or human: it joins the context, a hint at or
        before its end belonged to it and the end becomes the implicit hint (a later hint is for
        the next utterance and is kept), and the epoch moves."""
        def apply() -> None:
            self._context.add(turn)
            if match is not None:
                self._counters.hints_used += int(match.hinted)
                self._counters.follow_on_turns += int(match.follow_on)
            if self._hint is None or self._hint.start <= end:
                self._hint = UtteranceHint(end, None, explicit=False)
            self._new_epoch()
        self._change(apply)

    def reset(self) -> None:
        """A new dialogue: the context is forgotten (hints and neutral faces are kept)."""
        def apply() -> None:
            self._context.reset()
            self._new_epoch()
        self._change(apply)

    def register_neutral(self, person_id: str, face: np.ndarray) -> None:
        with self._lock:
            self._neutral[person_id] = face

    def neutral(self, person_id: Optional[str]) -> Optional[np.ndarray]:
        with self._lock:
            return self._neutral.get(person_id) if person_id is not None else None

    def match(self, start: float, person_id: Optional[str]) -> HintMatch:
        """The turn's start snapped to the latest hint when within the tolerance (and the hint's
        person when the turn names none)."""
        with self._lock:
            hint = self._hint
        if hint is None or abs(start - hint.start) > self._tolerance:
            return HintMatch(start, person_id, None)
        return HintMatch(hint.start, person_id if person_id is not None else hint.person_id, hint)

    # --- under the lock ---------------------------------------------------------------------
    def _change(self, apply: Callable[[], None]) -> None:
        self._probe("dialogue")
        with self._lock:
            apply()
            self._version += 1
        self._on_change()

    def _post_hint(self, hint: UtteranceHint) -> None:
        self._hint = hint
        self._counters.utterance_hints += int(hint.explicit)

    def _near(self) -> None:
        self._turn_near = True

    def _new_epoch(self) -> None:
        self._epoch += 1
        self._turn_near = False
