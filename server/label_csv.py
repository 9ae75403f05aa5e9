"""Labels of recorded sessions as CSV (``ugotme label DIR --import/--export``): the columns
``session,turn_id,label``, the session being the session folder's name.

Import checks every line first (the session exists, the turn is one of its human turns, the label
is known) and stores nothing unless all are good; problems name their line.
"""

from __future__ import annotations

import csv
import enum
import io
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence, TextIO, Union

from .labels import LabelError, LabelErrorCode, TurnLabel, append_label, check_label, describe, human_turn_ids
from .labels import read_labels
from .recording_reader import session_dirs

log = logging.getLogger(__name__)

__all__ = ["COLUMNS", "CsvCode", "CsvProblem", "ImportResult", "sessions_under", "parse_labels_csv",
           "import_labels", "export_labels"]

COLUMNS = ("session", "turn_id", "label")


class CsvCode(enum.Enum):
    """Why a CSV line was refused, beside the label refusals (``LabelErrorCode``)."""

    BAD_HEADER = "bad_header"
    BAD_ROW = "bad_row"
    BAD_TURN_ID = "bad_turn_id"
    UNKNOWN_SESSION = "unknown_session"


@dataclass(frozen=True)
class CsvProblem:
    """One refused line: its number (1 = the header), the code and the words."""

    line: int
    code: Union[CsvCode, LabelErrorCode]
    message: str


@dataclass(frozen=True)
class ImportResult:
    """What an import did: labels stored (0 when any line was refused) and the refusals."""

    stored: int
    problems: list[CsvProblem]


def sessions_under(path: Path) -> dict[str, Path]:
    """Session folder name -> folder: ``path`` itself when it is a session, else its sessions
    (RecordingError when there are none)."""
    return {p.name: p for p in session_dirs(path)}


def parse_labels_csv(text: str, sessions: dict[str, Path], allowed: Sequence[str],
                     annotator: str, now: float) -> tuple[list[tuple[Path, TurnLabel]], list[CsvProblem]]:
    """The labels of a CSV text, each with its session folder, and the problems of its lines."""
    rows = csv.reader(io.StringIO(text.lstrip("\ufeff"), newline=""))
    problems: list[CsvProblem] = []
    header = next(rows, None)
    cols = [c.strip().lower() for c in header] if header else []
    if not header or any(c not in cols for c in COLUMNS):
        return [], [CsvProblem(1, CsvCode.BAD_HEADER, f"the first line must name the columns {','.join(COLUMNS)}")]
    at = {c: cols.index(c) for c in COLUMNS}
    turns: dict[str, tuple[set[int], set[int]]] = {}
    out: list[tuple[Path, TurnLabel]] = []
    for row in rows:
        line = rows.line_num
        if not any(cell.strip() for cell in row):
            continue
        if len(row) < len(cols):
            problems.append(CsvProblem(line, CsvCode.BAD_ROW, f"{len(row)} columns, expected {len(cols)}"))
            continue
        name, raw_id, label = (row[at[c]].strip() for c in COLUMNS)
        if name not in sessions:
            problems.append(CsvProblem(line, CsvCode.UNKNOWN_SESSION, f"no session {name!r} here"))
            continue
        try:
            turn_id = int(raw_id)
        except ValueError:
            problems.append(CsvProblem(line, CsvCode.BAD_TURN_ID, f"turn_id {raw_id!r} is not an integer"))
            continue
        if name not in turns:
            turns[name] = human_turn_ids(sessions[name])
        item = TurnLabel(turn_id, label, annotator, now)
        try:
            check_label(item, allowed, *turns[name])
        except LabelError as exc:
            problems.append(CsvProblem(line, exc.code, f"session {name}: {describe(exc)}"))
            continue
        out.append((sessions[name], item))
    return out, problems


def import_labels(csv_path: Path, root: Path, allowed: Sequence[str], annotator: str) -> ImportResult:
    """Store the labels of ``csv_path`` in the sessions under ``root``, all of them or, when any
    line is refused, none (OSError when a file cannot be read or written)."""
    text = Path(csv_path).read_text(encoding="utf-8")
    labels, problems = parse_labels_csv(text, sessions_under(root), allowed, annotator, time.time())
    if problems:
        return ImportResult(0, problems)
    for session, item in labels:
        append_label(session, item, allowed)
    log.info("imported %d labels from %s", len(labels), csv_path)
    return ImportResult(len(labels), [])


def export_labels(root: Path, out: TextIO) -> int:
    """Write the last label of every labelled turn under ``root`` as CSV; returns the rows written."""
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(COLUMNS)
    n = 0
    for name, session in sessions_under(root).items():
        for turn_id, item in sorted(read_labels(session).items()):
            writer.writerow((name, turn_id, item.label))
            n += 1
    return n
