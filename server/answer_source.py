"""What a served bundle's answers come from, in words that are true: which components are
untrained, whether each of them is used for the answers, and what answers instead.

An untrained face encoder whose faces are not fused (``EngineOptions.use_faces="auto"``) is not
even loaded: the answers then come from text alone, and its being untrained does not make them
meaningless. Only an untrained component that answers does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional, Sequence

from ugotme.runtime.bundle.manifest import ROLE_FACE, ROLE_FUSION, ROLE_ONET, ROLE_PNET, ROLE_RNET, ROLE_TEXT

__all__ = ["AnswerSource", "answer_source", "engine_answer_source"]

FACE_ROLES: tuple[str, ...] = (ROLE_PNET, ROLE_RNET, ROLE_ONET, ROLE_FACE)
TEXT_ROLES: tuple[str, ...] = (ROLE_TEXT, ROLE_FUSION)


@dataclass(frozen=True)
class AnswerSource:
    """untrained_used: untrained components the answers go through (the emotions are then not
    meaningful); untrained_unused: untrained components that do not reach the answers; faces: whether
    face embeddings go into the answers; weights: where the answering weights came from, in words."""

    untrained_used: tuple[str, ...]
    untrained_unused: tuple[str, ...]
    faces: bool
    weights: str = ""

    @property
    def meaningful(self) -> bool:
        return not self.untrained_used

    def sentence(self) -> Optional[str]:
        """One line for the log and the console (None: every component is trained)."""
        unused = (f"untrained, not used for the answers: {', '.join(self.untrained_unused)}"
                  if self.untrained_unused else "")
        if self.untrained_used:
            return (f"UNTRAINED and used for the answers: {', '.join(self.untrained_used)}: the emotions are "
                    "NOT meaningful until a trained bundle is served" + (f"; {unused}" if unused else ""))
        if not unused:
            return None
        inputs = "text and faces" if self.faces else "text alone (faces are detected, not fused)"
        source = f" ({self.weights})" if self.weights else ""
        return f"{unused}; the answers come from {inputs}, through the trained text encoder and fusion{source}"


def answer_source(untrained: Sequence[str], faces: bool, weights: str = "") -> AnswerSource:
    """Sort ``untrained`` roles by whether they reach the answers (face roles only when ``faces``)."""
    answering = set(TEXT_ROLES) | (set(FACE_ROLES) if faces else set())
    return AnswerSource(untrained_used=tuple(r for r in untrained if r in answering),
                        untrained_unused=tuple(r for r in untrained if r not in answering),
                        faces=faces, weights=weights)


def engine_answer_source(engine: Any) -> AnswerSource:
    """The AnswerSource of an engine (EngineLike): faces are fused where its face encoder is loaded
    (the Engine leaves it out when its faces would not reach the fusion)."""
    untrained = list(engine.untrained_components)
    faces = ROLE_FACE in engine.loaded_graphs
    weights = ""
    manifest = engine.manifest
    if manifest is not None and ROLE_FUSION in manifest.graphs:
        spec = manifest.graphs[ROLE_FUSION]
        weights = spec.weights_source if spec.trained else ""
    return answer_source(untrained, faces, weights)
