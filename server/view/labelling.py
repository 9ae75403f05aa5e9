"""Labelling from the operator page: where a label of a turn goes (a ``LabelDesk``) and the HTTP
route the page posts to (``POST /label``; docs/PROTOCOL.md, "Operator view").

Two desks: ``SessionDesk`` labels the turns of one recorded session (``ugotme review``);
``RecorderDesk`` labels the live server's turns in the session folder the recorder wrote each to
(``serve --view --record``). ``NoDesk`` says why labelling is off (the live view without a recording).
"""

from __future__ import annotations

import getpass
import json
import logging
import time
from http import HTTPStatus
from pathlib import Path
from typing import Any, Callable, Optional, Protocol, Sequence

from ugotme.runtime.bundle.manifest import LABELS

from ..labels import SKIP, LabelError, LabelErrorCode, TurnLabel, append_label, describe, read_labels
from .http import Reply

log = logging.getLogger(__name__)

__all__ = ["LabelDesk", "SessionDesk", "RecorderDesk", "NoDesk", "LabelRoute", "default_annotator",
           "LABEL_PATH", "EVENT_LABEL"]

LABEL_PATH = "/label"
EVENT_LABEL = "label"
_MAX_BODY = 4096
LABELLING_OFF = "labelling_off"


def default_annotator() -> str:
    """The user name of this process (who labels, unless told)."""
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return "unknown"


class LabelDesk(Protocol):
    """Where the page's labels go."""

    def status(self) -> dict[str, Any]:
        """For the page's hello: enabled, reason (when off), labels (the allowed set, key order),
        skip, done (turn id -> label as stored)."""

    def label(self, turn_id: int, label: str) -> TurnLabel:
        """Store a label of ``turn_id`` (``LabelError`` when refused)."""


def _status(enabled: bool, reason: Optional[str], labels: Sequence[str],
            done: dict[int, TurnLabel]) -> dict[str, Any]:
    return {"enabled": enabled, "reason": reason, "labels": list(labels), "skip": SKIP,
            "done": {str(k): v.label for k, v in sorted(done.items())}}


class NoDesk:
    """Labelling off, with the reason the page shows."""

    def __init__(self, reason: str, labels: Sequence[str] = LABELS) -> None:
        self.reason = reason
        self.labels = tuple(labels)

    def status(self) -> dict[str, Any]:
        return _status(False, self.reason, self.labels, {})

    def label(self, turn_id: int, label: str) -> TurnLabel:
        """Never reached from the page: ``LabelRoute`` answers 409 from ``status()`` first."""
        raise RuntimeError(self.reason)


class SessionDesk:
    """The turns of one session folder (``ugotme review``)."""

    def __init__(self, session_dir: Path, annotator: str, labels: Sequence[str] = LABELS) -> None:
        self.session_dir = Path(session_dir)
        self.annotator = annotator
        self.labels = tuple(labels)

    def status(self) -> dict[str, Any]:
        return _status(True, None, self.labels, read_labels(self.session_dir))

    def label(self, turn_id: int, label: str) -> TurnLabel:
        item = TurnLabel(turn_id, label, self.annotator, time.time())
        append_label(self.session_dir, item, self.labels)
        return item


class _Sessions(Protocol):
    def session_of(self, turn_id: int) -> Optional[Path]: ...

    def session_paths(self) -> list[Path]: ...


class RecorderDesk:
    """The live server's turns, each in the session folder the recorder wrote it to."""

    def __init__(self, recorder: _Sessions, annotator: str, labels: Sequence[str] = LABELS) -> None:
        self.recorder = recorder
        self.annotator = annotator
        self.labels = tuple(labels)

    def status(self) -> dict[str, Any]:
        done: dict[int, TurnLabel] = {}
        for path in self.recorder.session_paths():
            done.update(read_labels(path))
        return _status(True, None, self.labels, done)

    def label(self, turn_id: int, label: str) -> TurnLabel:
        path = self.recorder.session_of(turn_id)
        if path is None:
            raise LabelError(LabelErrorCode.UNKNOWN_TURN, turn_id)
        item = TurnLabel(turn_id, label, self.annotator, time.time())
        append_label(path, item, self.labels)
        return item


def _error(status: HTTPStatus, code: str, message: str) -> Reply:
    return Reply.json(status, {"ok": False, "error": code, "message": message})


class LabelRoute:
    """``POST /label`` with ``{"turn_id": int, "label": str}`` (JSON): the desk stores it and
    ``published`` gets the label event's data (every open page shows it)."""

    post_paths = (LABEL_PATH,)

    def __init__(self, desk: LabelDesk, published: Callable[[dict[str, Any]], None]) -> None:
        self.desk = desk
        self.published = published

    def get(self, path: str, query: dict[str, list[str]]) -> Optional[Reply]:
        return None

    def post(self, path: str, body: bytes) -> Optional[Reply]:
        if path != LABEL_PATH:
            return None
        status = self.desk.status()
        if not status["enabled"]:
            return _error(HTTPStatus.CONFLICT, LABELLING_OFF, str(status["reason"]))
        if len(body) > _MAX_BODY:
            return _error(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, LabelErrorCode.BAD_FIELD.value, "body too large")
        try:
            data = json.loads(body)
        except (UnicodeDecodeError, json.JSONDecodeError):
            data = None
        if not isinstance(data, dict):
            return _error(HTTPStatus.BAD_REQUEST, LabelErrorCode.BAD_FIELD.value, "expected a JSON object")
        turn_id, label = data.get("turn_id"), data.get("label")
        if isinstance(turn_id, bool) or not isinstance(turn_id, int) or not isinstance(label, str):
            return _error(HTTPStatus.BAD_REQUEST, LabelErrorCode.BAD_FIELD.value,
                          "expected turn_id (integer) and label (text)")
        try:
            stored = self.desk.label(turn_id, label)
        except LabelError as exc:
            return _error(HTTPStatus.BAD_REQUEST, exc.code.value, describe(exc))
        except OSError as exc:
            log.error("cannot store the label of turn %d: %s", turn_id, exc)
            return _error(HTTPStatus.INTERNAL_SERVER_ERROR, "write_failed", f"cannot store the label: {exc}")
        event = {"turn_id": stored.turn_id, "label": stored.label, "annotator": stored.annotator,
                 "labelled_at": stored.labelled_at}
        self.published(event)
        return Reply.json(HTTPStatus.OK, {"ok": True, "label": event})
