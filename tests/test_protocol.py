"""Protocol layer: byte-exact round trips of every message type and typed decoding errors."""

from __future__ import annotations

import json

import pytest

from ugotme.runtime.errors import ProtocolError
from ugotme.runtime.manifest import LABELS
from ugotme.server import protocol as P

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


@pytest.mark.parametrize("parts, code", [
    ([], P.ERR_BAD_PARTS),
    ([b"\xff\xfe not utf-8"], P.ERR_BAD_ENCODING),
    ([b"{not json"], P.ERR_BAD_JSON),
    ([b"[1, 2]"], P.ERR_BAD_JSON),
    ([b'{"type":"reset","v":1,"id":NaN}'], P.ERR_BAD_JSON),
    ([b"[" * 30000 + b"]" * 30000], P.ERR_BAD_JSON),  # nesting deep enough to exhaust recursion
    ([_head(type="reset", id=1)], P.ERR_BAD_VERSION),
    ([_head(type="reset", v=99, id=1)], P.ERR_BAD_VERSION),
    ([_head(type="teleport", v=1)], P.ERR_UNKNOWN_TYPE),
    ([_head(type="reset", v=1, id=1), b"extra"], P.ERR_BAD_PARTS),
    ([_head(type="frame", v=1, seq=1, stamp=0.0)], P.ERR_BAD_PARTS),
    ([_head(type="turn", v=1, id=1, end=1.0)], P.ERR_BAD_FIELD),  # no text
    ([_head(type="utterance_start", v=1, id=1)], P.ERR_BAD_FIELD),  # no stamp
    ([_head(type="utterance_start", v=1, id=1, stamp="now")], P.ERR_BAD_FIELD),
    ([_head(type="utterance_start", v=1, id=-1, stamp=1.0)], P.ERR_BAD_FIELD),
    ([_head(type="turn", v=1, id=1, text=5, end=1.0)], P.ERR_BAD_FIELD),
    ([_head(type="turn", v=1, id=1, text="a", end="soon")], P.ERR_BAD_FIELD),
    ([_head(type="turn", v=1, id=1, text="a", end=1.0, from_robot=1)], P.ERR_BAD_FIELD),
    ([_head(type="turn", v=1, id=1, text="a", end=1.0, duration=-1.0)], P.ERR_BAD_FIELD),
    ([_head(type="turn", v=1, id=1, text="a" * (P.MAX_TEXT_CHARS + 1), end=1.0)], P.ERR_OVERSIZED),
    ([_head(type="frame", v=1, seq=1, stamp=0.0, format="png"), b"x"], P.ERR_BAD_FRAME),
    ([_head(type="frame", v=1, seq=1, stamp=0.0, format="bgr8"), b"xxx"], P.ERR_BAD_FRAME),
    ([_head(type="frame", v=1, seq=1, stamp=0.0, format="rgb8", width=2, height=2), b"x" * 11],
     P.ERR_BAD_FRAME),
    ([_head(type="frame", v=1, seq=1, stamp=0.0), b""], P.ERR_BAD_FRAME),
    ([_head(type="frame", v=1, seq=-1, stamp=0.0), b"x"], P.ERR_BAD_FIELD),
    ([b" " * (P.MAX_HEADER_BYTES + 1)], P.ERR_OVERSIZED),
    ([_head(type="frame", v=1, seq=1, stamp=0.0), b"x" * (P.MAX_MESSAGE_BYTES + 1)], P.ERR_OVERSIZED),
])
def test_malformed_messages_raise_typed_errors(parts: list[bytes], code: str) -> None:
    assert _code(parts) == code


def test_error_keeps_the_request_id_when_readable() -> None:
    with pytest.raises(P.MessageError) as info:
        P.decode([_head(type="turn", v=1, id=42, end=1.0)])
    assert info.value.request_id == 42


def test_nan_cannot_be_sent() -> None:
    with pytest.raises(P.MessageError) as info:
        P.Turn(id=1, text="a", end=float("nan")).to_frames()
    assert info.value.code == P.ERR_BAD_FIELD


def test_from_frames_checks_the_type() -> None:
    with pytest.raises(P.MessageError) as info:
        P.Turn.from_frames(P.Reset(id=1).to_frames())
    assert info.value.code == P.ERR_UNKNOWN_TYPE


def test_split_envelope_dealer_and_req() -> None:
    assert P.split_envelope([b"id", b"{}"]) == ([b"id"], [b"{}"])
    assert P.split_envelope([b"id", b"", b"{}"]) == ([b"id", b""], [b"{}"])


def test_every_error_code_is_documented() -> None:
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "PROTOCOL.md").read_text(encoding="utf-8")
    for code in P.ERROR_CODES:
        assert f"`{code}`" in doc, code
    for kind in P.MESSAGE_TYPES:
        assert f"`{kind}`" in doc, kind
