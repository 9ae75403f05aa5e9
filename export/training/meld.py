"""MELD transcripts: the ``{train,dev,test}_sent_emo.csv`` files read into dialogues in order.

Torch-free (csv + stdlib), so evaluation can use it too. MELD is GPL-3.0: it is read from the
user's folder (``../shared/data/meld`` in this project's tests), never copied into the repository.

Each row of a MELD csv is one utterance: ``Sr No., Utterance, Speaker, Emotion, Sentiment,
Dialogue_ID, Utterance_ID, Season, Episode, StartTime, EndTime``. Dialogues are returned sorted by
dialogue id, utterances by utterance id (the order the reference trains and evaluates in). Some
distributed copies of the csv are cp1252 rather than UTF-8, or carry UTF-8 decoded as cp1252
("â€™" for "’"); both are repaired on reading.
"""

from __future__ import annotations

import csv
import io
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

from ugotme.runtime.errors import UGotMeError
from ugotme.runtime.bundle.manifest import LABELS

log = logging.getLogger(__name__)

SPLITS: tuple[str, ...] = ("train", "dev", "test")
FILE_PATTERN = "{split}_sent_emo.csv"
REQUIRED_COLUMNS = ("Utterance", "Speaker", "Emotion", "Dialogue_ID", "Utterance_ID")
LABEL_INDEX = {name: i for i, name in enumerate(LABELS)}

__all__ = ["MeldError", "Utterance", "Dialogue", "SPLITS", "meld_file", "read_split", "flatten",
           "LABEL_INDEX"]


class MeldError(UGotMeError, ValueError):
    """A MELD file is missing or malformed (the message names the file and the row)."""


@dataclass(frozen=True)
class Utterance:
    dialogue_id: int
    utterance_id: int
    speaker: str
    text: str
    label: int  # index into runtime.bundle.manifest.LABELS
    start: str = ""  # "HH:MM:SS,mmm" as in the csv
    end: str = ""

    @property
    def emotion(self) -> str:
        return LABELS[self.label]

    @property
    def key(self) -> str:
        """The clip stem MELD uses for this utterance's video: ``dia{D}_utt{U}``."""
        return f"dia{self.dialogue_id}_utt{self.utterance_id}"


@dataclass(frozen=True)
class Dialogue:
    dialogue_id: int
    utterances: tuple[Utterance, ...]

    def __len__(self) -> int:
        return len(self.utterances)


def meld_file(meld_dir: Path, split: str) -> Path:
    if split not in SPLITS:
        raise MeldError(f"split {split!r} is not one of {SPLITS}")
    path = Path(meld_dir) / FILE_PATTERN.format(split=split)
    if not path.is_file():
        raise MeldError(f"{path}: MELD {split} csv not found (expected {FILE_PATTERN.format(split=split)} "
                        f"in {meld_dir})")
    return path


# UTF-8 bytes mis-decoded as cp1252, the usual damage in MELD copies.
_MOJIBAKE = {"â€™": "’", "â€˜": "‘", "â€œ": "“", "â€\x9d": "”", "â€”": "—", "â€“": "–",
             "â€¦": "…", "Ã©": "é", "Â ": " "}


def _decode(raw: bytes, path: Path) -> str:
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        log.warning("%s is not UTF-8; reading it as cp1252", path)
        text = raw.decode("cp1252", errors="replace")
    for bad, good in _MOJIBAKE.items():
        if bad in text:
            text = text.replace(bad, good)
    return text


def _clean(text: str) -> str:
    # Collapse inner runs of whitespace (some rows hold newlines or double spaces).
    return " ".join(text.split())


def read_split(meld_dir: Path, split: str) -> list[Dialogue]:
    """All dialogues of one split, in dialogue-id order, each with its utterances in order."""
    path = meld_file(meld_dir, split)
    text = _decode(path.read_bytes(), path)
    reader = csv.DictReader(io.StringIO(text, newline=""))
    missing = [c for c in REQUIRED_COLUMNS if c not in (reader.fieldnames or [])]
    if missing:
        raise MeldError(f"{path}: columns {missing} missing (header: {reader.fieldnames})")
    by_dialogue: dict[int, dict[int, Utterance]] = {}
    for row_no, row in enumerate(reader, start=2):
        try:
            d_id = int(row["Dialogue_ID"])
            u_id = int(row["Utterance_ID"])
        except (TypeError, ValueError) as exc:
            raise MeldError(f"{path}:{row_no}: bad dialogue/utterance id: {exc}") from exc
        emotion = (row["Emotion"] or "").strip().lower()
        if emotion not in LABEL_INDEX:
            raise MeldError(f"{path}:{row_no}: emotion {emotion!r} not in {LABELS}")
        utt_text = _clean(row["Utterance"] or "")
        if not utt_text:
            raise MeldError(f"{path}:{row_no}: empty utterance")
        utts = by_dialogue.setdefault(d_id, {})
        if u_id in utts:
            raise MeldError(f"{path}:{row_no}: utterance dia{d_id}_utt{u_id} appears twice")
        utts[u_id] = Utterance(d_id, u_id, _clean(row["Speaker"] or "") or "Speaker", utt_text,
                               LABEL_INDEX[emotion], (row.get("StartTime") or "").strip(),
                               (row.get("EndTime") or "").strip())
    dialogues = [Dialogue(d, tuple(utts[u] for u in sorted(utts))) for d, utts in sorted(by_dialogue.items())]
    log.info("MELD %s: %d dialogues, %d utterances from %s", split, len(dialogues),
             sum(len(d) for d in dialogues), path)
    return dialogues


def flatten(dialogues: Sequence[Dialogue]) -> Iterator[tuple[Dialogue, int]]:
    """(dialogue, index of the utterance in it) for every utterance, in order."""
    for d in dialogues:
        for i in range(len(d.utterances)):
            yield d, i
