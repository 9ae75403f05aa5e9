"""One turn, from its admission to its TurnResult: the text states, the faces, the answer.

``TurnRunner`` serialises turns, resets and neutral-face registrations (its lock) and runs each
under the scheduler's hold (after stopping a speculative run's), so the turn's graphs get both cores:

* a human turn: the turn's prompt, after the dialogue's context -> the speculation's claim (its
  run for that exact prompt, ``TextSpeculator``, ends and gives back the cores) -> the worker yields
  -> the claimed encoding, or the text encoder on both cores (the worker encodes its queued crops
  beside it when faces reach the fusion) -> the frame
  store, as the turn needs it (``_face_access``) -> ``turn_faces`` over the window's frames (the
  tail the worker had not reached, bounded under load) -> fusion, policy -> ``TurnResult``; when
  faces do not reach the fusion, the text-only answer comes before the store is touched;
* a robot turn: answered at once;
* either way the turn ends through ``DialogueState.end_turn`` (one path), so the worker restarts
  its speculation before its next unit. A turn that fails leaves the dialogue as it was.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import threading
import time
from typing import Optional

import numpy as np

from ugotme.runtime.assembly import EngineParts
from ugotme.runtime.bundle.manifest import ROLE_FACE
from ugotme.runtime.errors import TurnError
from ugotme.runtime.frames.decode import DecodedFrame
from ugotme.runtime.frames.ring import FrameRef
from ugotme.runtime.frames.store import NeutralFaceError
from ugotme.runtime.notes import Note, NoteCode
from ugotme.runtime.results import StageTimings, TurnResult
from ugotme.runtime.scheduling.scheduler import Access, TurnHold
from ugotme.runtime.text.prompt import Turn
from ugotme.runtime.turn.hints import HintMatch
from ugotme.runtime.text.speculation import Speculated
from ugotme.runtime.turn.models import Prompt, TextStates
from ugotme.runtime.vision.turn_faces import TurnFaceRequest, face_notes, turn_faces

log = logging.getLogger(__name__)

__all__ = ["TurnRunner"]


class TurnRunner:
    """Runs turns over an Engine's parts (see the module docstring)."""

    def __init__(self, parts: EngineParts) -> None:
        self._p = parts
        self._lock = threading.Lock()  # one turn, reset or registration at a time
        self._turn_id = 0

    def turn(self, turn: Turn, start: float, end: float, person_id: Optional[str], t0: float) -> TurnResult:
        """Answer an admitted turn whose window is ``start``..``end``."""
        p = self._p
        with self._lock:
            self._turn_id += 1
            if turn.from_robot:
                p.dialogue.end_turn(turn, end)  # the person's reply starts after the robot's turn
                p.tally.add(turns=1, robot_turns=1)
                return p.models.result(self._turn_id, from_robot=True, notes=[Note(NoteCode.ROBOT_TURN)],
                                       timings=StageTimings(total_ms=(time.perf_counter() - t0) * 1e3))
            match = p.dialogue.match(start, person_id)
            try:
                return self._human_turn(turn, self._turn_id, start, end, match, t0)
            except TurnError:  # e.g. the training prompt needs a speaker name the turn lacks
                p.tally.add(turn_errors=1)
                raise
            finally:
                if p.text_speculator is not None:  # speculation goes on, with the new context
                    p.text_speculator.release()

    def _human_turn(self, turn: Turn, turn_id: int, start: float, end: float, match: HintMatch,
                    t0: float) -> TurnResult:
        p = self._p
        timings = StageTimings()
        neutral = p.dialogue.neutral(match.person_id)
        notes = match.notes(start, neutral_registered=neutral is not None)
        request = self._face_request(match, neutral)
        prompt = p.models.prompt(turn, p.dialogue.context())
        # first the speculation: its run for this prompt ends (or is cancelled) and gives back the cores
        done, waited_ms = p.text_speculator.claim(prompt) if p.text_speculator is not None else (None, 0.0)
        with p.scheduler.hold() as hold:  # the worker parks at once: the graphs get both cores
            text, probs = self._text_states(prompt, done, waited_ms, notes, hold)
            timings.tokenize_ms, timings.text_encoder_ms = text.tokenize_ms, text.encode_ms
            early = None
            if not p.faces_fused:  # text alone: answered before the store is touched
                early = p.models.answer(text, np.zeros((0, p.store.dim), np.float32), probs)
            refs = p.ring.window(match.start, end)
            timings.vision_wait_ms, request = self._face_access(hold, request, refs)
            t = time.perf_counter()
            faces = turn_faces(p.store, p.face_speculation, refs, request)
            timings.vision_tail_ms = (time.perf_counter() - t) * 1e3
            fused = faces.embeddings if p.faces_fused else faces.embeddings[:0]
            answer = early if early is not None else p.models.answer(text, fused)
            p.dialogue.end_turn(turn, end, match)  # before the worker goes on: its next unit restarts
        timings.fusion_ms, timings.policy_ms = answer.fusion_ms, answer.policy_ms
        notes.extend(faces.notes)
        notes.extend(face_notes(faces, fused=p.faces_fused, use_faces=p.options.turn.use_faces,
                                encoder_trained=p.bundle.manifest.graphs[ROLE_FACE].trained))
        p.tally.add(turns=1, frames_tail=faces.tail_frames, faces_encoded_tail=faces.tail_encoded,
                    faces_reused=faces.reused)
        timings.total_ms = (time.perf_counter() - t0) * 1e3
        result = p.models.result(turn_id, from_robot=False, notes=notes, timings=timings, answer=answer,
                                 face_frames=len(fused), frames_in_window=faces.frames_in_window,
                                 frames_skipped=faces.frames_skipped, frames_failed=faces.frames_failed,
                                 faces_used=faces.used, window=(match.start, end))
        log.debug("turn %d: %s (%d faces, %.1f ms)", turn_id, answer.emotion, len(fused), timings.total_ms)
        return result

    def _text_states(self, prompt: Prompt, done: Optional[Speculated], waited_ms: float, notes: list[Note],
                     hold: TurnHold) -> tuple[TextStates, Optional[np.ndarray]]:
        """The speculative encoding of the turn's exact prompt, ``done`` (its ms: the wait for it),
        or the text encoder now; and the text-only probabilities when those were speculated too."""
        p = self._p
        if done is None:
            if p.faces_fused:  # the worker encodes the queued faces beside the text encoder
                hold.encode_queued()
            text = p.models.encode(prompt)
            if p.text_speculator is not None:
                p.text_speculator.note_cold(text.encode_ms, prompt.tokens)
            return text, None
        notes.append(Note(NoteCode.SPECULATIVE_TEXT))
        return dataclasses.replace(done.states, tokenize_ms=prompt.tokenize_ms, encode_ms=waited_ms), \
            done.probabilities

    def _face_access(self, hold: TurnHold, request: TurnFaceRequest,
                     refs: list[FrameRef]) -> tuple[float, TurnFaceRequest]:
        """Take the frame store as the turn's faces need it; returns the ms waited and the request.

        A turn that only reads the store does not wait for a parked frame. Nor does a bounded turn
        whose window already holds speaker crops (its tail would skip the frames the worker has
        not reached): it reads and encodes with the worker parked at a detector yield point, and
        the frame in flight, left out of this turn, is finished after it."""
        if not request.process_tail:
            return hold.store(Access.READ).waited_ms, request
        if request.tail_limit_with_faces != 0:
            return hold.store(Access.OWN).waited_ms, request
        grant = hold.store(Access.READ_ENCODE)
        if not grant.worker_parked:
            return grant.waited_ms, request
        if any(self._p.store.has_any_crop(r) for r in refs):
            return grant.waited_ms, dataclasses.replace(request, process_tail=False)
        return grant.waited_ms + hold.store(Access.OWN).waited_ms, request

    def _face_request(self, match: HintMatch, neutral: Optional[np.ndarray]) -> TurnFaceRequest:
        p = self._p
        bounded = p.options.bounded_tail
        tail = p.options.tail
        return TurnFaceRequest(
            max_frames=p.max_frames, selection=p.options.turn.frame_selection,
            neutral=neutral, neutral_id=match.person_id,
            neutral_anchor=p.options.turn.neutral_anchor,
            tail_limit=tail.max_frames if bounded else None,
            tail_limit_with_faces=tail.max_frames_with_faces if bounded else None,
            face_limit=tail.max_faces if bounded else None,
            process_tail=p.faces_fused or not bounded, encode_threads=p.options.sessions.turn_threads)

    def register_neutral(self, person_id: str, frame: DecodedFrame) -> None:
        """``person_id``'s neutral face from one decoded image (the store is owned meanwhile)."""
        p = self._p
        spec = p.text_speculator
        with self._lock, (spec.pause() if spec is not None else contextlib.nullcontext()), \
                p.scheduler.hold() as hold:
            hold.store(Access.OWN)
            try:
                face = p.store.neutral_face(frame)
            except NeutralFaceError as exc:
                raise NeutralFaceError(f"{person_id!r}: {exc}") from exc
        p.dialogue.register_neutral(person_id, face)

    def reset(self) -> None:
        """A new dialogue (between turns)."""
        with self._lock:
            self._p.dialogue.reset()
