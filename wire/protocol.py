"""The native wire protocol (docs/PROTOCOL.md): one dataclass per message type, each converting to
and from ZeroMQ multipart frames. Used by the server and the robot client alike.

Every message is ``[header, payload?]``: ``header`` is one UTF-8 JSON object (compact separators,
keys in dataclass field order, ``None`` fields left out, no NaN/Infinity) with ``type`` and ``v``
first; only ``frame`` messages carry a second, binary part (the image bytes). No pickle anywhere.

Decoding is strict and never trusts the peer: every failure is a :class:`MessageError` (a
``ProtocolError``) carrying one of the ``ERR_*`` codes, so the server can answer with an
``error`` reply naming it and keep serving. Checks run in the documented order (size, encoding,
JSON, version, type, part count, then the keys in field order, then value ranges); a key is
optional on the wire exactly when its field is ``Optional`` (absent or null means None); the
Python defaults of other fields are for writers only. Integers must fit in a signed 64-bit
integer; strings must be well-formed Unicode without control characters other than TAB, LF, CR
(``ugotme.text_check``). A frame's payload is carried, not judged: the runtime's one frame check
(format, sides, pixels, raw size) runs where the frame enters the engine. This module imports
nothing of the runtime or the server, so both ends use it.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import json
import types
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar, Collection, Optional, Sequence, Union

from ugotme.errors import ProtocolError, TextInputError
from ugotme.strict_json import Rules
from ugotme.strict_json import decode as strict_decode
from ugotme.frame_formats import FORMAT_JPEG
from ugotme.text_check import check_text

PROTOCOL_VERSION = 1
MAX_MESSAGE_BYTES = 8 * 1024 * 1024  # one message, all parts (a 1280x720 bgr8 frame is 2.7 MiB)
MAX_HEADER_BYTES = 64 * 1024
MAX_TEXT_CHARS = 4096  # one utterance
INT_MIN, INT_MAX = -(2**63), 2**63 - 1  # every integer on the wire fits a signed 64-bit integer
# libzmq's own per-part limit (zmq.MAXMSGSIZE), as a multiple of the message limit: larger parts
# make libzmq drop the connection before we see them, so it sits above the limit we check and
# answer ourselves (`oversized`).
ZMQ_MAXMSGSIZE_FACTOR = 4
ZMQ_MAXMSGSIZE = ZMQ_MAXMSGSIZE_FACTOR * MAX_MESSAGE_BYTES

class ErrorCode(str, enum.Enum):
    """The codes of ``error`` replies (and of the server's error counts); the value is the wire text."""

    BAD_PARTS = "bad_parts"  # wrong number of multipart parts
    OVERSIZED = "oversized"  # message or header over the limits
    BAD_ENCODING = "bad_encoding"  # header or text not UTF-8
    BAD_JSON = "bad_json"  # header not a JSON object
    BAD_VERSION = "unsupported_version"
    UNKNOWN_TYPE = "unknown_type"
    BAD_FIELD = "bad_field"  # a field missing, of the wrong type or out of range
    BAD_FRAME = "bad_frame"  # frame payload inconsistent with its header, or undecodable
    BAD_TURN = "bad_turn"  # the engine refused the turn (empty text, bad times)
    INTERNAL = "internal"  # unexpected server-side failure (our bug); the server keeps serving

    def __str__(self) -> str:
        return self.value

    def __format__(self, spec: str) -> str:
        return format(self.value, spec)


# Short names for the codes (the same enum members).
ERR_BAD_PARTS = ErrorCode.BAD_PARTS
ERR_OVERSIZED = ErrorCode.OVERSIZED
ERR_BAD_ENCODING = ErrorCode.BAD_ENCODING
ERR_BAD_JSON = ErrorCode.BAD_JSON
ERR_BAD_VERSION = ErrorCode.BAD_VERSION
ERR_UNKNOWN_TYPE = ErrorCode.UNKNOWN_TYPE
ERR_BAD_FIELD = ErrorCode.BAD_FIELD
ERR_BAD_FRAME = ErrorCode.BAD_FRAME
ERR_BAD_TURN = ErrorCode.BAD_TURN
ERR_INTERNAL = ErrorCode.INTERNAL
ERROR_CODES: tuple[str, ...] = tuple(c.value for c in ErrorCode)


class MessageError(ProtocolError):
    """A malformed wire message; ``code`` is one of ERROR_CODES, ``request_id`` the id if readable."""

    def __init__(self, code: str, message: str, request_id: Optional[int] = None) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.detail = message
        self.request_id = request_id


# --- messages ---------------------------------------------------------------------------------

@dataclass
class Message:
    """Base of every message. ``TYPE`` is the header's ``type``; ``PAYLOAD`` whether a part 2 exists."""

    TYPE: ClassVar[str] = ""
    PAYLOAD: ClassVar[bool] = False

    def header(self) -> dict[str, Any]:
        out: dict[str, Any] = {"type": self.TYPE, "v": PROTOCOL_VERSION}
        for f in dataclasses.fields(self):
            if f.name == "data":
                continue
            value = getattr(self, f.name)
            if value is not None:
                out[f.name] = _plain(value)
        return out

    def to_frames(self) -> list[bytes]:
        """The multipart frames of this message: [header JSON bytes] (+ [payload] for frames)."""
        try:
            head = json.dumps(self.header(), separators=(",", ":"), ensure_ascii=False,
                              allow_nan=False).encode("utf-8")
        except ValueError as exc:  # NaN or infinity in a float field
            raise MessageError(ERR_BAD_FIELD, f"{self.TYPE}: {exc}") from exc
        # The payload goes out as the caller's object (bytes, memoryview, ndarray): no copy.
        return [head, self.data] if self.PAYLOAD else [head]  # type: ignore[attr-defined]

    @classmethod
    def from_frames(cls, parts: Sequence[Any], max_bytes: int = MAX_MESSAGE_BYTES) -> "Message":
        """Decode ``parts`` (bytes, memoryviews or zmq.Frame) into an instance of ``cls``."""
        msg = decode(parts, max_bytes, accept=(cls.TYPE,))
        if not isinstance(msg, cls):  # decode checked the type: only a bug gets here
            raise TypeError(f"decode returned {type(msg).__name__} for {cls.__name__}")
        return msg

    def validate(self) -> None:
        """Range checks beyond types (override); raise MessageError(ERR_BAD_FIELD, ...)."""


def _check_id(msg: Message) -> None:
    """Request ids are integers >= 0 (echoed in the reply)."""
    rid = getattr(msg, "id")
    if rid < 0:
        raise MessageError(ERR_BAD_FIELD, f"{msg.TYPE}.id {rid} < 0")


@dataclass
class Frame(Message):
    """One camera frame (1:1 with ROS 2 sensor_msgs/CompressedImage, see PROTOCOL.md).

    data: the encoded image, ``format`` "jpeg" (any size) or raw "bgr8"/"rgb8" (row-major,
    exactly width * height * 3 bytes, uint8). ``stamp``: acquisition time, float seconds (the
    robot's clock, Unix epoch); ``seq``: per-stream counter, gaps count as dropped frames.
    """

    TYPE: ClassVar[str] = "frame"
    PAYLOAD: ClassVar[bool] = True
    seq: int
    stamp: float
    frame_id: str = "camera"
    format: str = FORMAT_JPEG
    width: Optional[int] = None
    height: Optional[int] = None
    data: Any = b""  # bytes-like: bytes, memoryview, or a uint8 ndarray

    def validate(self) -> None:
        if self.seq < 0:
            raise MessageError(ERR_BAD_FIELD, f"frame.seq {self.seq} < 0")


@dataclass
class Describe(Message):
    """Handshake request: the server answers with Info."""

    TYPE: ClassVar[str] = "describe"
    id: int = 0

    def validate(self) -> None:
        _check_id(self)


@dataclass
class Info(Message):
    """What the server is and serves (reply to Describe)."""

    TYPE: ClassVar[str] = "info"
    id: int
    protocol_version: int
    server: str  # "ugotme <version>"
    mode: str  # "native" | "compat-humanoidvle"
    bundle_version: str
    labels: list[str]
    untrained_components: list[str]
    frame_formats: list[str]
    max_message_bytes: int
    secure: bool  # CURVE on the server's sockets
    int8_fallbacks: Optional[list[str]] = None  # graphs whose int8 failed its self-check there; additive


@dataclass
class Turn(Message):
    """A dialogue turn from ASR (human) or the robot's own sentence (``from_robot``).

    ``end`` (float seconds, same clock as frame stamps) is required; the turn's frames are those
    stamped in [start, end], or [end - duration, end] when only ``duration`` is given.
    """

    TYPE: ClassVar[str] = "turn"
    id: int
    text: str
    end: float
    start: Optional[float] = None
    duration: Optional[float] = None
    speaker: Optional[str] = None
    from_robot: bool = False
    person_id: Optional[str] = None

    def validate(self) -> None:
        _check_id(self)
        if len(self.text) > MAX_TEXT_CHARS:
            raise MessageError(ERR_OVERSIZED, f"text of {len(self.text)} chars > {MAX_TEXT_CHARS}",
                               self.id)
        if self.duration is not None and self.duration < 0:
            raise MessageError(ERR_BAD_FIELD, f"turn.duration {self.duration} < 0", self.id)


@dataclass
class TurnReply(Message):
    """The answer to one Turn (``id`` echoes the turn id). ``emotion``/``expression`` are absent
    for the robot's own turns. ``timings``: milliseconds per stage (engine stages plus
    ``queue_ms`` and ``server_ms``, receipt to reply)."""

    TYPE: ClassVar[str] = "turn_result"
    id: int
    engine_turn: int
    probabilities: dict[str, float]
    used_faces: bool
    face_frames: int
    frames_in_window: int
    frames_skipped: int
    from_robot: bool
    bundle_version: str
    untrained_components: list[str]
    timings: dict[str, float]
    notes: list[str] = field(default_factory=list)
    emotion: Optional[str] = None
    expression: Optional[str] = None
    frames_failed: Optional[int] = None  # window frames unusable (corrupt, overwritten); additive
    note_codes: Optional[list[str]] = None  # the notes' codes, in the same order; additive


@dataclass
class UtteranceStart(Message):
    """A human utterance started at ``stamp`` (the robot's VAD/ASR; same clock as frame stamps):
    a hint that lets the server encode the utterance's faces as they stream in. Answered at once
    with UtteranceStarted (never queued behind turns). Optional: without it results are the same
    up to the tail bounds; the turn that ends the utterance still carries its own start."""

    TYPE: ClassVar[str] = "utterance_start"
    id: int
    stamp: float
    speaker: Optional[str] = None
    person_id: Optional[str] = None

    def validate(self) -> None:
        _check_id(self)


@dataclass
class UtteranceStarted(Message):
    TYPE: ClassVar[str] = "utterance_started"
    id: int = 0


@dataclass
class TurnPartial(Message):
    """An interim transcript of the utterance being spoken (streaming ASR): ``text`` so far at
    ``stamp`` (frame clock). Optional for robots; answered at once with PartialReceived (never
    queued behind turns). The server may encode it speculatively; the ``turn`` that ends the
    utterance is answered the same with or without partials."""

    TYPE: ClassVar[str] = "turn_partial"
    id: int
    text: str
    stamp: float
    speaker: Optional[str] = None
    person_id: Optional[str] = None

    def validate(self) -> None:
        _check_id(self)
        if len(self.text) > MAX_TEXT_CHARS:
            raise MessageError(ERR_OVERSIZED, f"text of {len(self.text)} chars > {MAX_TEXT_CHARS}",
                               self.id)


@dataclass
class PartialReceived(Message):
    TYPE: ClassVar[str] = "partial_received"
    id: int = 0


@dataclass
class Reset(Message):
    """Start a new dialogue (clears the context); answered with ResetDone, in turn order."""

    TYPE: ClassVar[str] = "reset"
    id: int = 0

    def validate(self) -> None:
        _check_id(self)


@dataclass
class ResetDone(Message):
    TYPE: ClassVar[str] = "reset_done"
    id: int = 0


@dataclass
class StatsRequest(Message):
    """Health/statistics request; answered at once (it never waits behind turns)."""

    TYPE: ClassVar[str] = "stats"
    id: int = 0

    def validate(self) -> None:
        _check_id(self)


@dataclass
class Stats(Message):
    """Server counters. ``latency_ms``: p50/p95/p99/mean/max over the last turns (receipt to
    reply, human turns), plus ``count``; ``errors``: malformed/failed messages per error code;
    ``engine``: the engine's own counters."""

    TYPE: ClassVar[str] = "stats_result"
    id: int
    uptime_s: float
    frames_received: int
    frames_dropped: int
    frames_decoded: int
    decode_errors: int
    turns_served: int
    turns_failed: int
    turns_queued: int
    errors: dict[str, int]
    latency_ms: dict[str, float]
    engine: dict[str, Any]
    recording: Optional[dict[str, Any]] = None  # the session recorder's counters (serve --record); additive


@dataclass
class Error(Message):
    """Reply to a malformed or failed request; ``id`` is the request's id when it was readable."""

    TYPE: ClassVar[str] = "error"
    code: str
    message: str
    id: Optional[int] = None


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.TYPE: cls for cls in (Frame, Describe, Info, Turn, TurnReply, Reset, ResetDone,
                              StatsRequest, Stats, Error, UtteranceStart, UtteranceStarted, TurnPartial,
                              PartialReceived)}
REQUEST_TYPES: tuple[str, ...] = (Describe.TYPE, Turn.TYPE, Reset.TYPE, StatsRequest.TYPE,
                                  UtteranceStart.TYPE, TurnPartial.TYPE)


# --- decoding ---------------------------------------------------------------------------------

def _nbytes(part: Any) -> int:
    buf = getattr(part, "buffer", part)  # zmq.Frame -> memoryview
    return memoryview(buf).nbytes


def _view(part: Any) -> Union[bytes, memoryview]:
    buf = getattr(part, "buffer", part)
    return buf if isinstance(buf, bytes) else memoryview(buf)


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not allowed")


def _readable_id(head: dict[str, Any]) -> Optional[int]:
    """The header's ``id`` when it is a valid one (an integer in 0..INT_MAX), else None."""
    rid = head.get("id")
    return rid if type(rid) is int and 0 <= rid <= INT_MAX else None


def _show(value: Any) -> str:
    """A short, safe description of a peer's value for an error message (never its full repr:
    it may be huge, deeply nested or hold characters a reply cannot carry)."""
    if value is None or isinstance(value, (bool, float)):
        return repr(value)
    if isinstance(value, int):
        return repr(value) if abs(value) < 10**20 else f"an integer of {value.bit_length()} bits"
    if isinstance(value, str):
        return repr(value[:32]) + ("..." if len(value) > 32 else "")  # repr escapes what JSON cannot carry
    return f"a JSON {'array' if isinstance(value, list) else 'object'}"


def parse_header(part: Any) -> dict[str, Any]:
    """Header bytes -> dict with valid ``type`` and ``v``; raises MessageError."""
    size = _nbytes(part)
    if size > MAX_HEADER_BYTES:
        raise MessageError(ERR_OVERSIZED, f"header of {size} bytes > {MAX_HEADER_BYTES}")
    try:
        text = bytes(_view(part)).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise MessageError(ERR_BAD_ENCODING, f"header is not UTF-8: {exc}") from exc
    try:
        head = json.loads(text, parse_constant=_reject_constant)
    except (ValueError, RecursionError) as exc:  # RecursionError: absurdly nested JSON
        raise MessageError(ERR_BAD_JSON, f"header is not JSON: {type(exc).__name__}: {exc}") from exc
    if not isinstance(head, dict):
        raise MessageError(ERR_BAD_JSON, f"header must be a JSON object, got {type(head).__name__}")
    rid = _readable_id(head)
    version = head.get("v")
    if type(version) is not int:
        raise MessageError(ERR_BAD_VERSION, f"header field 'v' must be an integer, got {_show(version)}",
                           rid)
    if version != PROTOCOL_VERSION:
        raise MessageError(ERR_BAD_VERSION, f"protocol version {_show(version)} (this side speaks "
                           f"{PROTOCOL_VERSION})", rid)
    kind = head.get("type")
    if type(kind) is not str or kind not in MESSAGE_TYPES:
        raise MessageError(ERR_UNKNOWN_TYPE, f"unknown message type {_show(kind)}", rid)
    return head


@functools.lru_cache(maxsize=None)
def _wire_fields(cls: type[Message]) -> tuple[tuple[str, Any, bool], ...]:
    """(name, annotation, optional on the wire) of each header field of ``cls``, in order."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        if f.name == "data":
            continue
        tp = hints[f.name]
        optional = typing.get_origin(tp) in (Union, types.UnionType) and type(None) in typing.get_args(tp)
        out.append((f.name, tp, optional))
    return tuple(out)


def decode(parts: Sequence[Any], max_bytes: int = MAX_MESSAGE_BYTES,
           accept: Optional[Collection[str]] = None) -> Message:
    """Multipart frames -> the Message they encode. ``accept``: the types valid where the message
    arrived (others are ERR_UNKNOWN_TYPE before their keys are looked at). Unknown header keys are
    ignored (a newer minor revision may add fields); a missing (or null) key that is not optional,
    or a mistyped one, is ERR_BAD_FIELD."""
    if len(parts) == 0:
        raise MessageError(ERR_BAD_PARTS, "empty message")
    total = sum(_nbytes(p) for p in parts)
    if total > max_bytes:
        raise MessageError(ERR_OVERSIZED, f"message of {total} bytes > {max_bytes}")
    head = parse_header(parts[0])
    cls = MESSAGE_TYPES[head["type"]]
    rid = _readable_id(head)
    if accept is not None and cls.TYPE not in accept:
        raise MessageError(ERR_UNKNOWN_TYPE, f"{cls.TYPE!r} is not accepted here (expected one of "
                           f"{', '.join(sorted(accept))})", rid)
    want = 2 if cls.PAYLOAD else 1
    if len(parts) != want:
        raise MessageError(ERR_BAD_PARTS, f"{cls.TYPE!r} has {want} part(s), got {len(parts)}", rid)
    kwargs: dict[str, Any] = {}
    for name, tp, optional in _wire_fields(cls):
        value = head.get(name)
        if value is None:
            if not optional:
                raise MessageError(ERR_BAD_FIELD, f"{cls.TYPE}: missing field {name!r}", rid)
            continue
        kwargs[name] = _coerce(tp, value, f"{cls.TYPE}.{name}", rid)
    if cls.PAYLOAD:
        kwargs["data"] = _view(parts[1])
    msg = cls(**kwargs)
    msg.validate()
    return msg


def _text(value: str, where: str, rid: Optional[int]) -> str:
    try:
        return check_text(value, where)
    except TextInputError as exc:
        raise MessageError(ERR_BAD_FIELD, str(exc), rid) from exc


def _coerce(tp: Any, value: Any, where: str, rid: Optional[int]) -> Any:
    """Check ``value`` (parsed JSON) against the annotation ``tp`` with the wire's rules (64-bit
    integers, finite doubles, every string checked as text). Raises MessageError(ERR_BAD_FIELD);
    TypeError for an annotation the walker does not know (our bug, not the peer's)."""
    return strict_decode(tp, value, where, lambda message: MessageError(ERR_BAD_FIELD, message, rid),
                         Rules(int_range=(INT_MIN, INT_MAX), check_str=lambda v, w: _text(v, w, rid), show=_show))


def _plain(value: Any) -> Any:
    """Dataclasses/tuples inside headers -> JSON-ready values."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    if isinstance(value, tuple):
        return list(value)
    return value


# --- ZMQ envelopes (ROUTER side) --------------------------------------------------------------

def split_envelope(parts: Sequence[Any]) -> tuple[list[Any], list[Any]]:
    """ROUTER input -> (envelope, body). A DEALER peer sends [identity, body...]; a REQ peer
    [identity, b"", body...]: the empty delimiter stays in the envelope and is echoed back."""
    if len(parts) >= 2 and _nbytes(parts[1]) == 0:
        return list(parts[:2]), list(parts[2:])
    return list(parts[:1]), list(parts[1:])


__all__ = ["PROTOCOL_VERSION", "MAX_MESSAGE_BYTES", "MAX_HEADER_BYTES", "MAX_TEXT_CHARS", "INT_MIN",
           "INT_MAX", "ZMQ_MAXMSGSIZE", "ZMQ_MAXMSGSIZE_FACTOR", "ERROR_CODES", "ErrorCode", "ERR_BAD_PARTS",
           "ERR_OVERSIZED", "ERR_BAD_ENCODING", "ERR_BAD_JSON", "ERR_BAD_VERSION", "ERR_UNKNOWN_TYPE",
           "ERR_BAD_FIELD", "ERR_BAD_FRAME", "ERR_BAD_TURN", "ERR_INTERNAL", "MessageError", "Message", "Frame",
           "Describe", "Info", "Turn", "TurnReply", "UtteranceStart", "UtteranceStarted", "TurnPartial",
           "PartialReceived", "Reset", "ResetDone",
           "StatsRequest", "Stats", "Error", "MESSAGE_TYPES", "REQUEST_TYPES", "decode", "parse_header",
           "split_envelope"]
