"""Real dialogue text for the benchmarks: MELD dev transcripts when available.

MELD is read from the user's folder (``--meld-dir``, ``$UGOTME_MELD_DIR``, else
``../shared/data/meld`` from the working directory, then from the checkout), never copied. Without
it a few built-in dialogue lines (written for this project) stand in, and the report says so.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Optional

import numpy as np

from ugotme.runtime.text.prompt import Tokenizer

log = logging.getLogger(__name__)

__all__ = ["DialogueText", "load_dialogues", "tokens_of_length", "resolve_meld_dir"]

MELD_ENV = "UGOTME_MELD_DIR"
_FALLBACK = (
    "Hey, did you get the tickets for tonight?", "No, I thought you were going to get them!",
    "Oh no. They were sold out by noon.", "Well, that is just great. What do we do now?",
    "We could still catch the late show, if you want.", "Fine, but you are buying the popcorn.",
    "I can't believe you forgot again.", "I'm sorry! I had a really long day at work.",
    "It's okay. Let's just go home and order pizza.", "That sounds perfect, honestly.",
)


class DialogueText:
    """Dialogues (lists of utterance texts, in order) and where they came from."""

    def __init__(self, dialogues: list[list[str]], source: str) -> None:
        if not dialogues or not any(dialogues):
            raise ValueError("no dialogue text")
        self.dialogues = [d for d in dialogues if d]
        self.source = source

    def turns(self) -> "list[tuple[int, str]]":
        """(dialogue index, utterance) for every utterance, in order."""
        return [(i, u) for i, d in enumerate(self.dialogues) for u in d]

    def long_dialogue(self, min_turns: int = 9) -> list[str]:
        """The first dialogue with at least ``min_turns`` utterances (the longest otherwise)."""
        for d in self.dialogues:
            if len(d) >= min_turns:
                return d
        return max(self.dialogues, key=len)


def resolve_meld_dir(meld_dir: Optional[Path] = None) -> Optional[Path]:
    beside = Path("..") / "shared" / "data" / "meld"
    checkout = Path(__file__).resolve().parents[1]  # a source checkout's root (an installed wheel: no MELD there)
    for cand in (meld_dir, os.environ.get(MELD_ENV), Path.cwd() / beside, checkout / beside):
        if cand and (Path(cand) / "dev_sent_emo.csv").is_file():
            return Path(cand).resolve()
    return None


def load_dialogues(meld_dir: Optional[Path] = None) -> DialogueText:
    folder = resolve_meld_dir(meld_dir)
    if folder is None:
        log.warning("no MELD folder found: benchmark turns use built-in dialogue lines")
        return DialogueText([list(_FALLBACK)], "built-in dialogue lines (no MELD folder)")
    from ugotme.export.training.meld import read_split

    dialogues = [[u.text for u in d.utterances] for d in read_split(folder, "dev")]
    return DialogueText(dialogues, f"MELD dev transcripts ({folder / 'dev_sent_emo.csv'})")


def tokens_of_length(tokenizer: Tokenizer, text: DialogueText, length: int) -> np.ndarray:
    """(1, length) int64 ids of real text: ``[bos] + tokens of consecutive utterances + [eos]``,
    no padding (the text encoder's cost at exactly ``length`` tokens)."""
    if length < 3:
        raise ValueError(f"length must be >= 3, got {length}")
    stream: list[int] = []
    for _, utt in text.turns():
        stream.extend(tokenizer.encode(utt)[1:-1])
        if len(stream) >= length:
            break
    while len(stream) < length - 2:  # a tiny fallback text: repeat it
        stream = stream + stream
    cfg = tokenizer.cfg
    ids = [cfg.bos_id] + stream[:length - 2] + [cfg.eos_id]
    return np.asarray([ids], np.int64)
