"""A turn's models: prompt -> tokenizer -> text encoder -> fusion -> policy.

``TurnModels`` holds one bundle's text side, fusion and policy and keeps no dialogue state (the
context is passed in: ``turn.dialogue`` owns it); each step returns a value with its time.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import onnxruntime as ort

from ugotme.errors import TextInputError
from ugotme.text_check import check_text

from ugotme.runtime.bundle.loader import Bundle
from ugotme.runtime.errors import TurnError
from ugotme.runtime.turn.fusion import Fusion, pad_faces, softmax
from ugotme.runtime.bundle.manifest import LABELS, ROLE_FUSION, ROLE_TEXT, Manifest
from ugotme.runtime.notes import Note, NoteCode
from ugotme.runtime.turn.policy import ExpressionPolicy
from ugotme.runtime.results import StageTimings, TurnResult, UsedFace
from ugotme.runtime.text.prompt import Tokenizer, Turn, build_input_ids, pad_batch, render
from ugotme.runtime.text.encoder import TextEncoder

log = logging.getLogger(__name__)

__all__ = ["TurnModels", "Prompt", "TextStates", "Answer"]


@dataclass(frozen=True)
class Prompt:
    """One turn's text-encoder input: ids, mask (1, T) int64 (context + prompt, truncated, padded)."""

    ids: np.ndarray
    mask: np.ndarray
    tokenize_ms: float

    @property
    def tokens(self) -> int:
        """Its length in tokens (what the text encoder's time grows with)."""
        return int(self.ids.shape[1])

    @property
    def key(self) -> bytes:
        """Identifies the input exactly (a speculative encoding is reused only for the same key)."""
        return self.ids.tobytes() + self.mask.tobytes()


@dataclass(frozen=True)
class TextStates:
    """The text encoder's output for one prompt: states (1, T, H) float32, mask (1, T) int64."""

    states: np.ndarray
    mask: np.ndarray
    tokenize_ms: float
    encode_ms: float


@dataclass(frozen=True)
class Answer:
    """The fusion's and the policy's answer: probabilities (7,) in LABELS order."""

    probabilities: np.ndarray
    emotion: str
    expression: str
    fusion_ms: float
    policy_ms: float


class TurnModels:
    """The text side, the fusion and the policy of one bundle."""

    def __init__(self, bundle: Bundle, *, context_turns: Optional[int], prompt: str, max_frames: int,
                 policy: ExpressionPolicy) -> None:
        m = bundle.manifest
        self.manifest = m
        self.bundle_version = bundle.version
        self.tokenizer = Tokenizer.from_bundle(bundle.path, m.text)
        self.text = TextEncoder(bundle.sessions[ROLE_TEXT], m.graphs[ROLE_TEXT], m.text)
        self.fusion = Fusion(bundle.sessions[ROLE_FUSION], m.graphs[ROLE_FUSION], m.fusion)
        turns = context_turns if context_turns is not None else m.text.context_turns
        self.text_cfg = dataclasses.replace(m.text, context_turns=turns)
        self.template = m.text.training_prompt if prompt == "training" else m.text.deployment_prompt
        self.context_turns = turns
        self.policy = policy
        self.max_frames = max_frames
        self.text_tokens = min(m.text.max_tokens, m.fusion.text_tokens)
        # every answer says when an int8 graph failed its self-check here (fp32 runs instead)
        fallbacks = bundle.int8_fallbacks
        self._load_notes = [Note(NoteCode.INT8_FALLBACK, {"graphs": ", ".join(fallbacks)})] if fallbacks else []

    def admit(self, text: object, speaker: object, from_robot: bool) -> Turn:
        """The turn as it may enter the dialogue context, or TurnError: well-formed text and speaker
        (ugotme.text_check), and it renders with the prompt template (the training prompt needs a
        speaker name), so a stored turn never fails a later one."""
        try:
            if isinstance(text, str):
                check_text(text, "turn text")
            if isinstance(speaker, str):
                check_text(speaker, "turn speaker")
        except TextInputError as exc:
            raise TurnError(str(exc)) from exc
        turn = Turn(text, speaker, bool(from_robot))  # type: ignore[arg-type]  # TurnError: not a string, empty
        render(self.template.turn, text=turn.text, speaker=turn.speaker)  # TurnError: speaker needed
        return turn

    def warm_up(self, face_embeddings: np.ndarray) -> None:
        """Run the text encoder and fusion once at their largest shapes (arenas sized now)."""
        m = self.manifest
        ids = np.full((1, self.text_tokens), m.text.mask_id, np.int64)  # no pads: every position runs
        ids[0, 0], ids[0, -1] = m.text.bos_id, m.text.eos_id
        mask = np.ones_like(ids)
        states = self.text.encode(ids, mask)
        face_emb, face_mask = pad_faces(face_embeddings, m.fusion)
        self.fusion.logits(states, mask, face_emb, face_mask)

    def prompt(self, turn: Turn, context: Sequence[Turn]) -> Prompt:
        """Tokenise ``turn`` after the previous turns ``context`` (oldest first)."""
        m: Manifest = self.manifest
        t = time.perf_counter()
        ids = build_input_ids(self.tokenizer, list(context), turn, self.template, self.text_cfg)[-self.text_tokens:]
        pad_to = self.text_tokens if m.fusion.padding == "exact" else None
        ids2, mask2 = pad_batch([ids], pad_to, m.text.pad_id)
        return Prompt(ids2, mask2, (time.perf_counter() - t) * 1e3)

    def encode(self, prompt: Prompt, encoder: Optional[TextEncoder] = None,
               run_options: Optional[ort.RunOptions] = None) -> TextStates:
        """Run the text encoder (``encoder``: another session of the same graph) on ``prompt``."""
        t = time.perf_counter()
        enc = encoder or self.text
        states = (enc.encode(prompt.ids, prompt.mask) if run_options is None
                  else enc.encode(prompt.ids, prompt.mask, run_options))
        return TextStates(states, prompt.mask, prompt.tokenize_ms, (time.perf_counter() - t) * 1e3)

    def fuse(self, text: TextStates, face_embeddings: np.ndarray, fusion: Optional[Fusion] = None) -> np.ndarray:
        """Fusion + softmax (``fusion``: another session of the same graph): probabilities (7,)."""
        face_emb, face_mask = pad_faces(face_embeddings, self.manifest.fusion)
        return softmax((fusion or self.fusion).logits(text.states, text.mask, face_emb, face_mask))[0]

    def answer(self, text: TextStates, face_embeddings: np.ndarray,
               probabilities: Optional[np.ndarray] = None) -> Answer:
        """Fusion + softmax (``probabilities``: already computed for exactly these inputs), then
        the expression for the most probable emotion."""
        t = time.perf_counter()
        probs = self.fuse(text, face_embeddings) if probabilities is None else probabilities
        t1 = time.perf_counter()
        emotion = LABELS[int(np.argmax(probs))]
        expression = self.policy.choose(emotion)
        return Answer(probs, emotion, expression, (t1 - t) * 1e3, (time.perf_counter() - t1) * 1e3)

    def result(self, turn_id: int, *, from_robot: bool, notes: list[Note], timings: StageTimings,
               answer: Optional[Answer] = None, face_frames: int = 0, frames_in_window: int = 0,
               frames_skipped: int = 0, frames_failed: int = 0, faces_used: Optional[list[UsedFace]] = None,
               window: Optional[tuple[float, float]] = None) -> TurnResult:
        """The TurnResult of a turn (robot turns: no answer)."""
        return TurnResult(
            turn_id=turn_id, emotion=answer.emotion if answer else None,
            probabilities={lab: float(p) for lab, p in zip(LABELS, answer.probabilities)} if answer else {},
            expression=answer.expression if answer else None, used_faces=face_frames > 0,
            face_frames=face_frames, frames_in_window=frames_in_window, frames_skipped=frames_skipped,
            from_robot=from_robot, bundle_version=self.bundle_version,
            untrained_components=list(self.manifest.untrained_components), timings=timings,
            notes=notes + self._load_notes,
            frames_failed=frames_failed, faces_used=list(faces_used or ()), window=window)
