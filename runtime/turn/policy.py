"""The expression policy: parallel empathy, the robot mirrors the recognised emotion.

Each emotion label maps to a list of robot animation names (variants); one variant is chosen per
turn with a seeded ``random.Random`` so a run is reproducible. The default table holds the
reference's Ameca "Chat Expressions" projects (lipzh5/HumanoidVLE ``const.py``, EMOTION_TO_ANIM:
neutral -> Neutral, surprise -> Surprised, fear -> Fear, sadness -> Sad, joy -> Happy,
disgust -> Dislike, anger -> Angry). The reference's joy list also holds
``Chat_G2_Happy_with_audio.project``; it plays a sound, so the default leaves it out (a user table
may add it back).

A user table is a JSON object ``{label: [name, ...]}`` with every label of ``LABELS`` present
and each list non-empty (ManifestError otherwise, naming the problem).
"""

from __future__ import annotations

import json
import logging
import random
from pathlib import Path
from typing import Mapping, Optional, Sequence

from ugotme.runtime.errors import ManifestError
from ugotme.runtime.bundle.manifest import LABELS

log = logging.getLogger(__name__)

_ANIM = "Chat Expressions.dir/Chat_G2_{}.project"

DEFAULT_EXPRESSIONS: dict[str, tuple[str, ...]] = {
    "neutral": (_ANIM.format("Neutral"),),
    "surprise": tuple(_ANIM.format(f"Surprised_{i}") for i in (1, 2)),
    "fear": tuple(_ANIM.format(f"Fear_{i}") for i in (1, 2)),
    "sadness": tuple(_ANIM.format(f"Sad_{i}") for i in (1, 2)),
    "joy": tuple(_ANIM.format(f"Happy_{i}") for i in (1, 2)),
    "disgust": tuple(_ANIM.format(f"Dislike_{i}") for i in (1, 2)),
    "anger": tuple(_ANIM.format(f"Angry_{i}") for i in (1, 2, 3)),
}

__all__ = ["ExpressionPolicy", "DEFAULT_EXPRESSIONS", "load_table", "validate_table"]


def validate_table(table: Mapping[str, Sequence[str]], where: str = "expression table"
                   ) -> dict[str, tuple[str, ...]]:
    """Check a label -> names table; returns it as label -> tuple of names."""
    if not isinstance(table, Mapping):
        raise ManifestError(f"{where}: must be an object label -> list of names")
    missing = [lab for lab in LABELS if lab not in table]
    unknown = sorted(k for k in table if k not in LABELS)
    if missing or unknown:
        raise ManifestError(f"{where}: missing labels {missing}, unknown labels {unknown}")
    out: dict[str, tuple[str, ...]] = {}
    for lab in LABELS:
        names = table[lab]
        if isinstance(names, str) or not isinstance(names, Sequence) or not names:
            raise ManifestError(f"{where}: {lab!r} needs a non-empty list of names, got {names!r}")
        bad = [n for n in names if not isinstance(n, str) or not n.strip()]
        if bad:
            raise ManifestError(f"{where}: {lab!r} has invalid names {bad!r}")
        out[lab] = tuple(names)
    return out


def load_table(path: Path) -> dict[str, tuple[str, ...]]:
    """Read and validate a JSON expression table."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ManifestError(f"expression table {path}: cannot read: {exc}") from exc
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ManifestError(f"expression table {path}: not valid JSON: {exc}") from exc
    return validate_table(data, f"expression table {path}")


class ExpressionPolicy:
    """emotion label -> robot expression name, variant chosen by a seeded RNG."""

    def __init__(self, table: Optional[Mapping[str, Sequence[str]]] = None, seed: Optional[int] = None
                 ) -> None:
        self.table = validate_table(table if table is not None else DEFAULT_EXPRESSIONS)
        self.seed = seed
        self._rng = random.Random(seed)

    @classmethod
    def from_file(cls, path: Path, seed: Optional[int] = None) -> "ExpressionPolicy":
        return cls(load_table(path), seed)

    def choose(self, emotion: str) -> str:
        """The expression to play for ``emotion`` (one of LABELS; ManifestError otherwise)."""
        names = self.table.get(emotion)
        if names is None:
            raise ManifestError(f"emotion {emotion!r} not in {list(LABELS)}")
        return names[0] if len(names) == 1 else names[self._rng.randrange(len(names))]

    def reset(self) -> None:
        """Restart the variant sequence (same seed -> same sequence)."""
        self._rng = random.Random(self.seed)
