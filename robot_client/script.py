"""Dialogue turns for the robot client: a script file (JSON lines with times) or stdin.

Script lines (blank lines and lines starting with ``#`` are skipped)::

  {"at": 3.0, "text": "I got the job!", "duration": 1.8, "speaker": "Ann"}
  {"at": 5.5, "text": "Congratulations!", "robot": true}
  {"at": 9.0, "reset": true}
  {"at": 10.0, "text": "Hello?", "direction_deg": -20}
  {"at": 11.2, "text": "I got", "partial": true}
  {"at": 11.8, "text": "I got the job!", "partial": true}
  {"at": 12.0, "text": "I got the job!", "duration": 1.5}

``at``: seconds after streaming starts at which the turn ends (when ASR would deliver it);
``duration``: how long it was spoken (its frames are the last ``duration`` seconds before
``at``; default 2 s); ``robot``: the robot's own sentence (context only); ``reset``: start a new
dialogue; ``direction_deg``: the sound direction the robot's microphones reported (turns the head);
``partial``: an interim transcript of the utterance being spoken, delivered at ``at`` (sent as the
native ``turn_partial``; the server may encode it speculatively; the final turn follows).
Lines are decoded strictly (``ugotme.strict_json``: known keys, exact JSON types, ints accepted for
numbers); ``end``, ``start`` and ``from_robot`` (the names `ugotme infer` reads) are accepted for
``at``, ``at - duration`` and ``robot`` (README: "Turns files"; ``ugotme/turns_file.py`` reads the
lines: UTF-8, a byte-order mark skipped, errors naming FILE:LINE). A human turn's start
(``at - duration``, :attr:`ScriptTurn.start`) is when the robot client sends the native
``utterance_start`` hint, as a VAD would (RobotClient ``utterance_hints``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Optional, TextIO

from ugotme.strict_json import decode
from ugotme.turns_file import json_line, json_lines, rename_keys

DEFAULT_DURATION_S = 2.0
ALIASES = {"end": "at", "from_robot": "robot"}  # `ugotme infer`'s names for the same keys


class ScriptError(ValueError):
    """A malformed turn script line (names the line)."""


@dataclass(frozen=True)
class ScriptTurn:
    at: float  # seconds after the start of streaming (turn end)
    text: str = ""
    duration: float = DEFAULT_DURATION_S
    speaker: Optional[str] = None
    robot: bool = False
    reset: bool = False
    direction_deg: Optional[float] = None
    partial: bool = False

    @property
    def start(self) -> float:
        """Seconds after the start of streaming at which the utterance began (``at - duration``)."""
        return self.at - self.duration

    @property
    def human(self) -> bool:
        """A human turn (final: not a partial transcript)."""
        return not self.robot and not self.reset and not self.partial


def parse_line(line: str, where: str = "line") -> Optional[ScriptTurn]:
    """One script line -> ScriptTurn (None for blank and comment lines)."""
    obj = json_line(line, where, ScriptError)
    return None if obj is None else parse_object(obj, where)


def parse_object(obj: dict, where: str) -> ScriptTurn:
    """One script line's JSON object -> ScriptTurn (raises ScriptError naming ``where``). ``end``
    and ``from_robot`` are read as ``at`` and ``robot``; ``start`` as ``duration = at - start``."""
    obj = rename_keys(obj, ALIASES, where, ScriptError)
    if "start" in obj:
        start = obj.pop("start")
        if "duration" in obj:
            raise ScriptError(f"{where}: give 'start' or 'duration', not both")
        at = obj.get("at")
        for key, value in (("start", start), ("at", at)):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ScriptError(f"{where}: '{key}' must be a number of seconds, got {value!r}")
        obj["duration"] = at - start
    if "person_id" in obj:
        raise ScriptError(f"{where}: 'person_id' is read by `ugotme infer` only")
    turn = decode(ScriptTurn, obj, where, ScriptError)  # strict: known keys, exact types
    if not (math.isfinite(turn.at) and turn.at >= 0 and math.isfinite(turn.duration) and turn.duration >= 0):
        raise ScriptError(f"{where}: 'at' and 'duration' must be finite and >= 0")
    if not turn.reset and not turn.text.strip():
        raise ScriptError(f"{where}: a turn needs 'text' (or 'reset': true)")
    if turn.partial and (turn.robot or turn.reset):
        raise ScriptError(f"{where}: a partial transcript is a human's ('robot'/'reset' not allowed)")
    return turn


def load_script(path: Path) -> list[ScriptTurn]:
    """All turns of a script file, sorted by time."""
    turns = [parse_object(obj, f"{path}:{no}") for no, obj in json_lines(path, ScriptError)]
    return sorted(turns, key=lambda t: t.at)


def stdin_turns(stream: TextIO, clock_start: float, now: Callable[[], float]) -> Iterator[ScriptTurn]:
    """Turns typed on ``stream`` (or piped from an ASR): a line is a human utterance ending now;
    ``/partial TEXT`` an interim transcript of it; ``/robot TEXT`` the robot's sentence; ``/reset``
    a new dialogue; ``/quit`` (or end of input) stops."""
    for line in stream:
        line = line.strip()
        if not line:
            continue
        at = max(0.0, now() - clock_start)
        if line == "/quit":
            return
        if line == "/reset":
            yield ScriptTurn(at=at, reset=True)
        elif line.startswith("/partial "):
            yield ScriptTurn(at=at, text=line[len("/partial "):], partial=True)
        elif line.startswith("/robot "):
            yield ScriptTurn(at=at, text=line[len("/robot "):], robot=True)
        else:
            yield ScriptTurn(at=at, text=line)
