"""Protocol layer: byte-exact round trips of every message type and typed decoding errors."""

from __future__ import annotations

import json

import pytest

from ugotme.runtime.errors import ProtocolError
from ugotme.runtime.bundle.manifest import LABELS
from ugotme.wire import protocol as P

JPEG_BYTES = b"\xff\xd8fake-jpeg\xff\xd9"

SAMPLES: list[P.Message] = [
    P.Frame(seq=7, stamp=1717000000.04, frame_id="left_eye_camera", format="jpeg", data=JPEG_BYTES),
    P.Frame(seq=0, stamp=0.5, format="bgr8", width=2, height=1, data=bytes(range(6))),
    P.Describe(id=1),
    P.Info(id=1, protocol_version=1, server="ugotme 0.1.0", mode="native", bundle_version="b1",
           labels=list(LABELS), untrained_components=["fusion"], frame_formats=["jpeg", "bgr8", "rgb8"],
           max_message_bytes=P.MAX_MESSAGE_BYTES, secure=False),
    P.Turn(id=3, text="Oh my God, are you serious? ¡Qué bien!", end=12.5, start=10.0, speaker="Ann"),
    P.Turn(id=4, text="Nice to meet you.", end=13.0, duration=1.5, from_robot=True),
    P.TurnReply(id=3, engine_turn=2, probabilities={k: 1.0 / 7 for k in LABELS}, used_faces=True,
                face_frames=40, frames_in_window=62, frames_skipped=22, from_robot=False,
                bundle_version="b1", untrained_components=[], timings={"total_ms": 81.25, "queue_ms": 0.5},
                notes=["strided"], emotion="joy", expression="Chat Expressions.dir/Chat_G2_Happy_1.project"),
    P.TurnReply(id=4, engine_turn=3, probabilities={}, used_faces=False, face_frames=0, frames_in_window=0,
                frames_skipped=0, from_robot=True, bundle_version="b1", untrained_components=["fusion"],
                timings={}),
    P.TurnReply(id=5, engine_turn=4, probabilities={k: 1.0 / 7 for k in LABELS}, used_faces=True,
                face_frames=4, frames_in_window=7, frames_skipped=2, from_robot=False, bundle_version="b1",
                untrained_components=[], timings={}, frames_failed=1),
    P.UtteranceStart(id=8, stamp=1717000003.2),
    P.UtteranceStart(id=9, stamp=4.5, speaker="Ann", person_id="ann-01"),
    P.UtteranceStarted(id=9),
    P.TurnPartial(id=10, text="I got the", stamp=4.9),
    P.TurnPartial(id=11, text="I got the job", stamp=5.2, speaker="Ann", person_id="ann-01"),
    P.PartialReceived(id=11),
    P.Reset(id=5), P.ResetDone(id=5), P.StatsRequest(id=6),
    P.Stats(id=6, uptime_s=3.5, frames_received=10, frames_dropped=1, frames_decoded=9, decode_errors=1,
            turns_served=2, turns_failed=0, turns_queued=0, errors={"bad_json": 1},
            latency_ms={"p50": 80.0, "p95": 95.0, "p99": 99.0}, engine={"ring": 640, "nested": {"a": [1]}}),
    P.Error(code=P.ERR_BAD_JSON, message="header is not JSON", id=9),
    P.Error(code=P.ERR_OVERSIZED, message="too big"),
]


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: m.TYPE)
def test_round_trip_is_byte_exact(msg: P.Message) -> None:
    frames = msg.to_frames()
    back = P.decode(frames)
    assert type(back) is type(msg)
    assert back == msg
    assert [bytes(f) for f in back.to_frames()] == [bytes(f) for f in frames]
    assert type(msg).from_frames(frames) == msg


def test_frame_wire_bytes_are_as_documented() -> None:
    frames = P.Frame(seq=7, stamp=1.25, frame_id="left_eye_camera", data=JPEG_BYTES).to_frames()
    assert frames[0] == (b'{"type":"frame","v":1,"seq":7,"stamp":1.25,"frame_id":"left_eye_camera",'
                         b'"format":"jpeg"}')
    assert frames[1] is JPEG_BYTES  # the payload is not copied


def test_turn_wire_bytes_are_as_documented() -> None:
    frames = P.Turn(id=3, text="héllo", end=2.0, duration=1.5).to_frames()
    assert frames == ['{"type":"turn","v":1,"id":3,"text":"héllo","end":2.0,"duration":1.5,'
                      '"from_robot":false}'.encode("utf-8")]


def test_utterance_start_wire_bytes_are_as_documented() -> None:
    frames = P.UtteranceStart(id=8, stamp=1717000003.2).to_frames()
    assert frames == [b'{"type":"utterance_start","v":1,"id":8,"stamp":1717000003.2}']
    assert P.UtteranceStarted(id=8).to_frames() == [b'{"type":"utterance_started","v":1,"id":8}']
    assert P.UtteranceStart.TYPE in P.REQUEST_TYPES


def test_turn_partial_wire_bytes_are_as_documented() -> None:
    frames = P.TurnPartial(id=10, text="I got the", stamp=4.9).to_frames()
    assert frames == [b'{"type":"turn_partial","v":1,"id":10,"text":"I got the","stamp":4.9}']
    assert P.PartialReceived(id=10).to_frames() == [b'{"type":"partial_received","v":1,"id":10}']
    assert P.TurnPartial.TYPE in P.REQUEST_TYPES and P.PartialReceived.TYPE not in P.REQUEST_TYPES
    with pytest.raises(P.MessageError) as err:
        P.decode([b'{"type":"turn_partial","v":1,"id":3,"text":"x"}'])
    assert err.value.code == P.ERR_BAD_FIELD and err.value.request_id == 3  # stamp is required
    with pytest.raises(P.MessageError) as err:
        P.TurnPartial(id=4, text="a" * (P.MAX_TEXT_CHARS + 1), stamp=1.0).validate()
    assert err.value.code == P.ERR_OVERSIZED


def test_unknown_header_keys_are_ignored() -> None:
    head = {"type": "reset", "v": 1, "id": 2, "future_field": [1, 2]}
    assert P.decode([json.dumps(head).encode()]) == P.Reset(id=2)


def _code(parts: list[bytes]) -> str:
    with pytest.raises(P.MessageError) as info:
        P.decode(parts)
    assert isinstance(info.value, ProtocolError)
    return info.value.code


def _head(**fields: object) -> bytes:
    return json.dumps(fields).encode()


def _turn(**fields: object) -> bytes:
    """A complete turn header with ``fields`` changed (None removes a key)."""
    head: dict[str, object] = {"type": "turn", "v": 1, "id": 1, "text": "a", "end": 1.0, "duration": 1.0,
                               "from_robot": False}
    head.update(fields)
    return json.dumps({k: v for k, v in head.items() if v is not None}).encode()


def _frame(**fields: object) -> bytes:
    head: dict[str, object] = {"type": "frame", "v": 1, "seq": 1, "stamp": 0.0, "frame_id": "cam",
                               "format": "jpeg"}
    head.update(fields)
    return json.dumps({k: v for k, v in head.items() if v is not None}).encode()


@pytest.mark.parametrize("parts, code", [
    ([], P.ERR_BAD_PARTS),
    ([b"\xff\xfe not utf-8"], P.ERR_BAD_ENCODING),
    ([b"{not json"], P.ERR_BAD_JSON),
    ([b"[1, 2]"], P.ERR_BAD_JSON),
    ([b'{"type":"reset","v":1,"id":NaN}'], P.ERR_BAD_JSON),
    ([b"[" * 30000 + b"]" * 30000], P.ERR_BAD_JSON),  # nesting deep enough to exhaust recursion
    ([_head(type="reset", id=1)], P.ERR_BAD_VERSION),
    ([_head(type="reset", v=99, id=1)], P.ERR_BAD_VERSION),
    ([_head(type="reset", v=2**64, id=1)], P.ERR_BAD_VERSION),
    ([_head(type="teleport", v=1)], P.ERR_UNKNOWN_TYPE),
    ([_head(type=[], v=1, id=5)], P.ERR_UNKNOWN_TYPE),  # a type that is not a string
    ([_head(type={}, v=1, id=5)], P.ERR_UNKNOWN_TYPE),
    ([_head(type=None, v=1, id=5)], P.ERR_UNKNOWN_TYPE),
    ([b'{"type":' + b"[" * 900 + b"]" * 900 + b',"v":1}'], P.ERR_UNKNOWN_TYPE),
    ([_head(type="reset", v=1, id=1), b"extra"], P.ERR_BAD_PARTS),
    ([_frame()], P.ERR_BAD_PARTS),
    ([_turn(text=None)], P.ERR_BAD_FIELD),  # no text
    ([_turn(from_robot=None)], P.ERR_BAD_FIELD),  # required: no default on the wire
    ([_head(type="reset", v=1)], P.ERR_BAD_FIELD),  # no id
    ([_head(type="describe", v=1, id=None)], P.ERR_BAD_FIELD),  # null is absent
    ([_head(type="stats", v=1, id=-1)], P.ERR_BAD_FIELD),
    ([_head(type="stats", v=1, id=2**63)], P.ERR_BAD_FIELD),  # beyond a signed 64-bit integer
    ([_head(type="utterance_start", v=1, id=1)], P.ERR_BAD_FIELD),  # no stamp
    ([_head(type="utterance_start", v=1, id=1, stamp="now")], P.ERR_BAD_FIELD),
    ([_head(type="utterance_start", v=1, id=-1, stamp=1.0)], P.ERR_BAD_FIELD),
    ([_head(type="utterance_start", v=1, id=1, stamp=1.0, person_id="a\x00")], P.ERR_BAD_FIELD),
    ([_turn(text=5)], P.ERR_BAD_FIELD),
    ([_turn(end="soon")], P.ERR_BAD_FIELD),
    ([_turn(end=10**400)], P.ERR_BAD_FIELD),  # an integer beyond the float range
    ([_turn(end=float("inf"))], P.ERR_BAD_JSON),  # written as Infinity
    ([_turn(end=[1.0])], P.ERR_BAD_FIELD),
    ([_turn(from_robot=1)], P.ERR_BAD_FIELD),
    ([_turn(duration=-1.0)], P.ERR_BAD_FIELD),
    ([_turn(id=2**64)], P.ERR_BAD_FIELD),
    ([_turn(text="Nice to meet you \udc80 too.")], P.ERR_BAD_FIELD),  # a lone surrogate
    ([_turn(text="\ud83d\ude00 ok")], None),  # an escaped surrogate pair is one character
    ([_turn(text="tab\there\r\nnew line")], None),  # TAB, CR, LF are allowed
    ([_turn(text="nul \x00 inside")], P.ERR_BAD_FIELD),
    ([_turn(text="esc \x1b[31m")], P.ERR_BAD_FIELD),
    ([_turn(text="c1 \x85")], P.ERR_BAD_FIELD),
    ([_turn(speaker="Ann\udc80")], P.ERR_BAD_FIELD),
    ([_turn(text="a" * (P.MAX_TEXT_CHARS + 1))], P.ERR_OVERSIZED),
    ([_frame(format=None), b"x"], P.ERR_BAD_FIELD),  # required: no default on the wire
    ([_frame(frame_id=None), b"x"], P.ERR_BAD_FIELD),
    ([_frame(frame_id="cam\udc80"), b"x"], P.ERR_BAD_FIELD),
    ([_frame(seq=-1), b"x"], P.ERR_BAD_FIELD),
    ([_frame(seq=2**64), b"x"], P.ERR_BAD_FIELD),
    ([_frame(seq=2**63), b"x"], P.ERR_BAD_FIELD),
    ([_frame(width=2**64), b"x"], P.ERR_BAD_FIELD),
    ([b" " * (P.MAX_HEADER_BYTES + 1)], P.ERR_OVERSIZED),
    ([_frame(), b"x" * (P.MAX_MESSAGE_BYTES + 1)], P.ERR_OVERSIZED),
])
def test_malformed_messages_raise_typed_errors(parts: list[bytes], code: str) -> None:
    if code is None:
        P.decode(parts)  # accepted
        return
    assert _code(parts) == code


def test_checks_run_in_the_documented_order() -> None:
    """size -> encoding -> JSON -> version -> type -> parts -> keys -> values."""
    assert _code([b"\xff" * (P.MAX_HEADER_BYTES + 1)]) == P.ERR_OVERSIZED
    assert _code([b'\xff{"v":2}']) == P.ERR_BAD_ENCODING
    assert _code([b'{"v":2,"type":"nope"']) == P.ERR_BAD_JSON
    assert _code([_head(type="nope", v=2)]) == P.ERR_BAD_VERSION
    assert _code([_head(type="nope", v=1), b"extra"]) == P.ERR_UNKNOWN_TYPE
    assert _code([_turn(text=None), b"extra"]) == P.ERR_BAD_PARTS
    assert _code([_turn(text=None, id=-1)]) == P.ERR_BAD_FIELD  # missing before out of range
    with pytest.raises(P.MessageError) as info:  # a type valid elsewhere: refused before its keys
        P.decode([_head(type="info", v=1)], accept=P.REQUEST_TYPES)
    assert info.value.code == P.ERR_UNKNOWN_TYPE
    with pytest.raises(P.MessageError) as info:
        P.decode([_turn(), b"x"], accept=(P.Frame.TYPE,))
    assert info.value.code == P.ERR_UNKNOWN_TYPE


def _documented_keys() -> dict[str, dict[str, bool]]:
    """PROTOCOL.md's key tables: message type -> {key: optional (marked ``?``)}. A table belongs to
    the type named by the heading above it, or by a line "`type`:" just before it."""
    import re
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "PROTOCOL.md").read_text(encoding="utf-8")
    tables: dict[str, dict[str, bool]] = {}
    owner = None
    for line in doc.splitlines():
        heading = re.match(r"^###\s+`(\w+)`", line)
        label = re.match(r"^`(\w+)`:\s*$", line)
        if heading or label:
            owner = (heading or label).group(1)
            continue
        if line.startswith("## "):
            owner = None
        row = re.match(r"^\| `(\w+)`(\?)? \|", line)
        if row and owner is not None:
            tables.setdefault(owner, {})[row.group(1)] = row.group(2) == "?"
    return tables


def test_documented_keys_match_the_decoder() -> None:
    """Every key of every table in PROTOCOL.md, and whether it is optional (``?``), is what the
    decoder requires, and the other way round."""
    tables = _documented_keys()
    for cls in (P.Frame, P.Turn, P.TurnReply, P.UtteranceStart, P.Info, P.Stats, P.Error):
        wire = {name: optional for name, _, optional in P._wire_fields(cls)}
        assert tables.get(cls.TYPE) == wire, cls.TYPE


def test_documented_frame_format_spellings_are_what_the_runtime_reads() -> None:
    """PROTOCOL.md's `format` row names every spelling the runtime's frame check reads; each maps to
    one of the names `describe` lists, and a name outside them is refused."""
    import re
    from pathlib import Path

    from ugotme.frame_formats import FRAME_FORMATS
    from ugotme.runtime.errors import FrameDecodeError
    from ugotme.runtime.frames.decode import normalise_format

    doc = (Path(__file__).resolve().parents[1] / "docs" / "PROTOCOL.md").read_text(encoding="utf-8")
    row = next(line for line in doc.splitlines() if line.startswith("| `format` | str |"))
    spellings = [s for s in re.findall(r"`([^`]+)`", row) if s not in ("format", "describe", "frame_formats",
                                                                          "bad_frame", "jpeg compressed")]
    assert set(FRAME_FORMATS) <= set(spellings) and {"JPEG", "jpg", "bgr8; jpeg compressed bgr8"} <= set(spellings)
    for spelling in spellings:
        assert normalise_format(spelling) in FRAME_FORMATS, spelling
    for refused in ("png", "bgr", "jpeg2000", ""):
        with pytest.raises(FrameDecodeError):
            normalise_format(refused)


# Frame content is judged once, by the runtime's frame check where the frame enters the engine
# (runtime/frames/ring.py, runtime/frames/decode.py): the wire carries these, the ring refuses them.
FRAME_CONTENT_CASES = [
    dict(fmt="png", data=b"x"), dict(fmt="bgr8", data=b"xxx"),
    dict(fmt="rgb8", width=2, height=2, data=b"x" * 11),
    dict(fmt="rgb8", width=16385, height=1, data=b"x" * 3 * 16385), dict(fmt="jpeg", data=b""),
]


@pytest.mark.parametrize("case", FRAME_CONTENT_CASES)
def test_frame_content_is_carried_by_the_wire_and_refused_by_the_runtime(case):
    from ugotme.runtime.errors import FrameDecodeError
    from ugotme.runtime.frames.ring import FrameRing

    header = _frame(format=case["fmt"], width=case.get("width"), height=case.get("height"))
    msg = P.decode([header, case["data"]])
    assert isinstance(msg, P.Frame) and bytes(msg.data) == case["data"]
    ring = FrameRing(capacity=2, max_bytes_per_slot=1 << 17)
    with pytest.raises(FrameDecodeError):
        ring.push(msg.data, msg.stamp, msg.seq, msg.format, msg.width, msg.height)
    assert ring.refused == 1 and len(ring) == 0
