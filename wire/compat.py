"""The HumanoidVLE-compatible wire format (docs/PROTOCOL.md, "Compat mode"): the request parts, the
reply codes and the reset sentence of the paper's robot-side scripts. Used by the server's compat
mode and by the robot client's stand-in for such a robot.

A request is ``[task, utterance, ts_end, duration, from_ameca]`` (all UTF-8, after the ROUTER
identity); a reply ``[b"1", animation]`` or ``[b"2", b"None"]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

from ugotme.errors import TextInputError
from ugotme.text_check import check_text

from . import protocol as P

__all__ = ["RESET_UTTERANCE", "CODE_SUCCESS", "CODE_FAIL", "FAIL_REPLY", "SILENT_REPLY", "REQUEST_PARTS",
           "CompatRequest", "parse_request"]

RESET_UTTERANCE = "ameca starts new dialogue"
CODE_SUCCESS = b"1"
CODE_FAIL = b"2"
FAIL_REPLY = [CODE_FAIL, b"None"]
SILENT_REPLY = [CODE_SUCCESS, b""]
REQUEST_PARTS = 5  # after the ROUTER identity


@dataclass(frozen=True)
class CompatRequest:
    task: str
    utterance: str
    ts_end: float
    duration: float
    from_robot: bool
    arrival: float  # time.time() when the request reached the server


def parse_request(body: Sequence[bytes], arrival: float) -> CompatRequest:
    """``[task, utterance, ts_end, duration, from_ameca]`` -> CompatRequest; MessageError otherwise.
    Checked in this order: part count, UTF-8, utterance length, utterance characters (as the
    native protocol's strings: ugotme.text_check), the numbers."""
    if len(body) != REQUEST_PARTS:
        raise P.MessageError(P.ERR_BAD_PARTS, f"expected {REQUEST_PARTS} parts after the identity, "
                             f"got {len(body)}")
    try:
        task, utterance, ts_end, duration, from_ameca = (bytes(b).decode("utf-8") for b in body)
    except UnicodeDecodeError as exc:
        raise P.MessageError(P.ERR_BAD_ENCODING, f"part is not UTF-8: {exc}") from exc
    if len(utterance) > P.MAX_TEXT_CHARS:
        raise P.MessageError(P.ERR_OVERSIZED, f"utterance of {len(utterance)} chars")
    try:
        check_text(utterance, "utterance")
    except TextInputError as exc:
        raise P.MessageError(P.ERR_BAD_FIELD, str(exc)) from exc
    try:
        end, dur, robot = float(ts_end), float(duration), int(from_ameca)
    except ValueError as exc:
        raise P.MessageError(P.ERR_BAD_FIELD, f"ts_end/duration/from_ameca: {exc}") from exc
    if not (math.isfinite(end) and math.isfinite(dur)) or dur < 0:
        raise P.MessageError(P.ERR_BAD_FIELD, f"ts_end {ts_end[:32]!r} / duration {duration[:32]!r}")
    return CompatRequest(task, utterance, end, dur, robot > 0, arrival)
