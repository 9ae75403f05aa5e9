"""Annotators' labels of a recorded session's human turns, kept beside the recording in
``labels.jsonl`` (recording_format.py): append-only, one JSON line per labelling, the last line of a
turn wins, so a relabel never rewrites what an annotator said before.

Each line is ``{"turn_id": int, "label": str, "annotator": str, "labelled_at": float}``; the label is
one of the bundle's labels (``ugotme.runtime.bundle.manifest.LABELS``) or ``"skip"`` (looked at, not
labelled). Refusals are ``LabelError`` with a ``LabelErrorCode``; ``describe`` renders one as text
for the command line and the operator page.
"""

from __future__ import annotations

import enum
import json
import logging
import math
import os
import threading
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Optional, Sequence

from ..errors import UGotMeError
from .recording_format import LABELS_FILE, TURNS_FILE, open_append, read_jsonl

log = logging.getLogger(__name__)

__all__ = ["LABELS_FILE", "SKIP", "TurnLabel", "LabelErrorCode", "LabelError", "describe", "read_labels",
           "append_label", "human_turn_ids", "check_label"]

SKIP = "skip"

_append_lock = threading.Lock()  # one writer at a time per process: lines never interleave


@dataclass(frozen=True)
class TurnLabel:
    """One annotator's label of one human turn (``labelled_at``: UNIX seconds)."""

    turn_id: int
    label: str
    annotator: str
    labelled_at: float


class LabelErrorCode(enum.Enum):
    """Why a label was refused (the value is what the operator page and the CSV tools report)."""

    UNKNOWN_LABEL = "unknown_label"
    UNKNOWN_TURN = "unknown_turn"
    NOT_HUMAN_TURN = "not_human_turn"
    BAD_FIELD = "bad_field"
    NOT_A_SESSION = "not_a_session"


_MESSAGES = {
    LabelErrorCode.UNKNOWN_LABEL: "unknown label {detail!r} (expected one of {allowed})",
    LabelErrorCode.UNKNOWN_TURN: "no turn {detail} in this session",
    LabelErrorCode.NOT_HUMAN_TURN: "turn {detail} is the robot's own sentence, not a human turn",
    LabelErrorCode.BAD_FIELD: "malformed label: {detail}",
    LabelErrorCode.NOT_A_SESSION: "{detail}: not a session folder (no turns.jsonl)",
}


class LabelError(UGotMeError, ValueError):
    """A refused label: ``code`` says why, ``detail`` what (the label, the turn id, the field)."""

    def __init__(self, code: LabelErrorCode, detail: Any = None, allowed: Sequence[str] = ()) -> None:
        self.code = code
        self.detail = detail
        self.allowed = tuple(allowed)
        super().__init__(describe(self))


def describe(error: LabelError) -> str:
    """The one-line text of a refusal."""
    allowed = ", ".join([*error.allowed, SKIP]) if error.allowed else SKIP
    return _MESSAGES[error.code].format(detail=error.detail, allowed=allowed)


def _parse(item: dict[str, Any]) -> Optional[TurnLabel]:
    turn_id, label = item.get("turn_id"), item.get("label")
    annotator, at = item.get("annotator", ""), item.get("labelled_at")
    if isinstance(turn_id, bool) or not isinstance(turn_id, int) or not isinstance(label, str):
        return None
    if not isinstance(annotator, str) or isinstance(at, bool) or not isinstance(at, (int, float)):
        return None
    return TurnLabel(turn_id, label, annotator, float(at))


def read_labels(session_dir: Path) -> dict[int, TurnLabel]:
    """The current label of each labelled turn of ``session_dir`` (the last line per turn wins); a
    torn last line is skipped, as is a malformed line elsewhere (logged). No file: no labels."""
    path = Path(session_dir) / LABELS_FILE
    items, _ = read_jsonl(path)
    out: dict[int, TurnLabel] = {}
    for n, item in enumerate(items):
        label = _parse(item)
        if label is None:
            log.warning("%s: entry %d is not a label, skipped", path, n + 1)
            continue
        out[label.turn_id] = label
    return out


def human_turn_ids(session_dir: Path) -> tuple[set[int], set[int]]:
    """(human turn ids, robot turn ids) of the session's turns.jsonl (``LabelError`` NOT_A_SESSION
    when there is none)."""
    path = Path(session_dir) / TURNS_FILE
    if not path.exists():
        raise LabelError(LabelErrorCode.NOT_A_SESSION, str(session_dir))
    turns, _ = read_jsonl(path)
    human: set[int] = set()
    robot: set[int] = set()
    for turn in turns:
        tid = turn.get("id")
        if isinstance(tid, bool) or not isinstance(tid, int):
            continue
        (robot if turn.get("from_robot") else human).add(tid)
    return human, robot


def check_label(label: TurnLabel, allowed: Sequence[str], human: set[int], robot: set[int]) -> None:
    """Refuse (``LabelError``) a label that is not in ``allowed`` or "skip", or a turn id that is not
    one of ``human``."""
    if isinstance(label.turn_id, bool) or not isinstance(label.turn_id, int):
        raise LabelError(LabelErrorCode.BAD_FIELD, f"turn_id {label.turn_id!r} is not an integer")
    if not isinstance(label.annotator, str):
        raise LabelError(LabelErrorCode.BAD_FIELD, f"annotator {label.annotator!r} is not text")
    if (isinstance(label.labelled_at, bool) or not isinstance(label.labelled_at, (int, float))
            or not math.isfinite(label.labelled_at)):
        raise LabelError(LabelErrorCode.BAD_FIELD, f"labelled_at {label.labelled_at!r} is not a finite time")
    if label.label != SKIP and label.label not in allowed:
        raise LabelError(LabelErrorCode.UNKNOWN_LABEL, label.label, allowed)
    if label.turn_id in robot and label.turn_id not in human:
        raise LabelError(LabelErrorCode.NOT_HUMAN_TURN, label.turn_id)
    if label.turn_id not in human:
        raise LabelError(LabelErrorCode.UNKNOWN_TURN, label.turn_id)


def _ends_torn(path: Path) -> bool:
    """Whether ``path`` ends without a newline (a write cut short)."""
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        if f.tell() == 0:
            return False
        f.seek(-1, os.SEEK_END)
        return f.read(1) != b"\n"


def append_label(session_dir: Path, label: TurnLabel, allowed: Sequence[str]) -> None:
    """Append ``label`` to the session's labels.jsonl (created 0600), flushed and fsync'd before it
    returns. ``allowed`` is the label set (the bundle's labels); "skip" is always accepted. Refuses
    with ``LabelError`` an unknown label and a turn id that is not a human turn of turns.jsonl."""
    session_dir = Path(session_dir)
    human, robot = human_turn_ids(session_dir)
    check_label(label, allowed, human, robot)
    line = json.dumps(asdict(label), allow_nan=False, ensure_ascii=False).encode("utf-8") + b"\n"
    path = session_dir / LABELS_FILE
    with _append_lock, open_append(path) as f:
        if _ends_torn(path):
            line = b"\n" + line  # close a torn line left by a crash, so this one stays whole
        f.write(line)
        f.flush()
        os.fsync(f.fileno())
    log.debug("labelled turn %d of %s: %s", label.turn_id, session_dir, label.label)
