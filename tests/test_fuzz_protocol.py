"""Property-based fuzzing of both wire protocols on real sockets (127.0.0.1, free ports).

Hostile headers (wrong types, nesting, huge integers, lone surrogates, NUL and other control
characters), random part counts and payloads, interleaved with valid turns, against the runtime
Engine on a stub bundle. The oracle is a second Engine (no server) fed only what the server
accepted: after every bad message the next valid turn must get exactly the answer that engine
gives (so nothing refused left a trace in the dialogue), every request gets exactly one reply, and
the server's ``internal`` counter stays 0. Examples are bounded and derandomized (repeatable in CI).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Optional

import cv2
import numpy as np
import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ugotme.runtime.engine import Engine, EngineOptions
from ugotme.runtime.errors import TurnError
from ugotme.wire import compat as C
from ugotme.wire import protocol as P
from ugotme.server.server import Server, ServerOptions

pytestmark = pytest.mark.timeout(300)

REPLY_TIMEOUT_MS = 5000
MAX_MESSAGE = 1 << 18  # small, so "oversized" is cheap to reach
FUZZ = dict(deadline=None, derandomize=True, database=None, print_blob=True,
            suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                   HealthCheck.filter_too_much])


# --- strategies -------------------------------------------------------------------------------

EDGE_STRINGS = ["", " ", "\x00", "a\x00b", "\udc80", "\ud800", "Nice to meet you \udc80 too.",
                "\ud83d\ude00", "\U0001f600", "\x7f", "\x85", "\x1b[31m", "\u2028", "\ufeff", "\ufffe",
                "\uffff", "\U0010ffff", "\t\n\r", "ameca starts new dialogue", "jpeg", "bgr8", "turn",
                "frame", "x" * (P.MAX_TEXT_CHARS + 1)]
EDGE_INTS = [0, -1, 1, 2**31, 2**53 + 1, 2**63 - 1, 2**63, 2**64, 2**64 + 5, -(2**63), -(2**63) - 1,
             10**30, -(10**30), 10**400, 16384, 16385, 65535]
EDGE_FLOATS = [0.0, -0.0, 1e-308, 5e-324, 1e308, -1e308, float("nan"), float("inf"), float("-inf"),
               1717000000.5]

surrogates = st.integers(0xD800, 0xDFFF).map(chr)
any_char = st.characters(exclude_categories=()) | surrogates | st.sampled_from(["\x00", "\x7f", "\x9f"])
nasty_text = st.text(any_char, max_size=24) | st.sampled_from(EDGE_STRINGS)
nasty_int = st.integers() | st.integers(-(2**70), 2**70) | st.sampled_from(EDGE_INTS)
nasty_scalar = (st.none() | st.booleans() | nasty_int | st.floats() | st.sampled_from(EDGE_FLOATS)
                | nasty_text)
json_value = st.recursive(nasty_scalar, lambda inner: st.lists(inner, max_size=3)
                          | st.dictionaries(nasty_text, inner, max_size=3), max_leaves=6)
good_text = st.text(st.characters(exclude_categories=("Cs", "Cc")), min_size=1, max_size=30).filter(
    lambda s: s.strip() != "")
stamp = st.floats(0.0, 1e4, allow_nan=False)

REQUEST_KINDS = ["describe", "stats", "reset", "turn", "utterance_start"]
OTHER_KINDS = ["frame", "info", "turn_result", "reset_done", "stats_result", "error", "utterance_started",
               "warp", "TURN", ""]


def valid_header(kind: str, rid: int) -> dict[str, Any]:
    """A header that decodes (before mutation) for each request kind; others get a bare header."""
    head: dict[str, Any] = {"type": kind, "v": 1}
    if kind in ("describe", "stats", "reset"):
        head["id"] = rid
    elif kind == "turn":
        head.update(id=rid, text="hello there", end=5.0, duration=1.0, from_robot=False)
    elif kind == "utterance_start":
        head.update(id=rid, stamp=4.0)
    elif kind == "frame":
        head.update(seq=rid, stamp=1.0, frame_id="cam", format="jpeg")
    return head


@st.composite
def mutated_header(draw: st.DrawFn, kinds: list[str]) -> dict[str, Any]:
    head = valid_header(draw(st.sampled_from(kinds)), draw(st.integers(0, 2**31)))
    for op in draw(st.lists(st.sampled_from(["set", "set", "del", "add", "type", "v"]), min_size=1,
                            max_size=3)):
        if op == "set" and head:
            head[draw(st.sampled_from(sorted(head)))] = draw(json_value)
        elif op == "del" and head:
            del head[draw(st.sampled_from(sorted(head)))]
        elif op == "add":
            head[draw(nasty_text)] = draw(json_value)
        elif op == "type":
            head["type"] = draw(st.sampled_from(REQUEST_KINDS + OTHER_KINDS) | json_value)
        elif op == "v":
            head["v"] = draw(json_value)
    keys = draw(st.permutations(list(head)))
    return {k: head[k] for k in keys}


def encode_json(value: Any, ascii_only: bool) -> bytes:
    text = json.dumps(value, ensure_ascii=ascii_only, allow_nan=True)
    return text.encode("utf-8", "surrogatepass")  # lone surrogates as (invalid) UTF-8 bytes


def deep(n: int, key: str = "type") -> bytes:
    return b'{"' + key.encode() + b'":' + b"[" * n + b"]" * n + b',"v":1,"id":3}'


RAW_HEADERS = [b"", b"null", b"[]", b"{}", b'{"v":1}', b'{"type":"turn"}', b"\xef\xbb\xbf{}", b"\xff",
               b'{"type":"stats","v":1,"id":1,"id":"x"}', b'{"type":"stats","v":1.0,"id":1}',
               b'{"type":"stats","v":true,"id":1}', b'{"type":"stats","v":1,"id":1e400}',
               b'{"type":"turn","v":1,"id":1,"text":"a","end":1' + b"0" * 400 + b',"from_robot":false}',
               b'{"type":"stats","v":1,"id":' + b"9" * 5000 + b"}", b'{"type":"reset","v":1,"id":-0}',
               b'{"type":"stats","v":1,"id":NaN}', deep(50), deep(900), deep(980), deep(995),
               deep(3000), deep(40000), deep(990, "id"), b" " * (P.MAX_HEADER_BYTES + 1)]


# Each key of each type, and the values worth trying for it (near-valid messages: one or two keys
# off, the rest valid, so the message gets as far as the engine).
KEY_VALUES: dict[str, dict[str, st.SearchStrategy[Any]]] = {
    "describe": {"id": nasty_int}, "stats": {"id": nasty_int}, "reset": {"id": nasty_int},
    "turn": {"id": nasty_int, "text": nasty_text, "end": nasty_scalar, "start": nasty_scalar,
             "duration": nasty_scalar, "speaker": nasty_text, "from_robot": nasty_scalar,
             "person_id": nasty_text},
    "utterance_start": {"id": nasty_int, "stamp": nasty_scalar, "speaker": nasty_text,
                        "person_id": nasty_text},
    "frame": {"seq": nasty_int, "stamp": nasty_scalar, "frame_id": nasty_text, "format": nasty_text,
              "width": nasty_int, "height": nasty_int},
}


@st.composite
def near_valid_header(draw: st.DrawFn, kinds: list[str]) -> dict[str, Any]:
    kind = draw(st.sampled_from([k for k in kinds if k in KEY_VALUES] + ["turn"] * (len(kinds) > 1)))
    head = valid_header(kind, draw(st.integers(0, 2**31)))
    if kind == "turn" and draw(st.booleans()):
        head["from_robot"] = True  # a robot turn enters the context without inference
    keys = KEY_VALUES[kind]
    names = sorted(keys) + ["text"] * 3 * (kind == "turn")  # the text is what reaches the context
    for _ in range(draw(st.sampled_from([1, 1, 1, 2]))):
        key = draw(st.sampled_from(names))
        head[key] = draw(keys[key])
    return head


@st.composite
def header_bytes(draw: st.DrawFn, kinds: list[str]) -> bytes:
    choice = draw(st.sampled_from(["near"] * 6 + ["mutated"] * 2 + ["raw", "random"]))
    if choice == "raw":
        return draw(st.sampled_from(RAW_HEADERS))
    if choice == "random":
        return draw(st.binary(max_size=40)) if draw(st.booleans()) else encode_json(draw(json_value), True)
    if choice == "mutated":
        return encode_json(draw(mutated_header(kinds)), draw(st.booleans()))
    return encode_json(draw(near_valid_header(kinds)), draw(st.sampled_from([True, True, True, False])))


@st.composite
def bad_request(draw: st.DrawFn) -> list[bytes]:
    """A request body (no envelope): a hostile header and 0-3 extra parts."""
    parts = [draw(header_bytes(REQUEST_KINDS + OTHER_KINDS))]
    shape = draw(st.sampled_from(["one"] * 12 + ["none", "huge", "more", "more"]))
    if shape == "none":
        return []
    if shape == "huge":
        return parts + [b"x" * (MAX_MESSAGE + 1)]
    if shape == "more":
        return parts + draw(st.lists(st.binary(max_size=16), min_size=1, max_size=3))
    return parts


def jpeg_header_only(width: int, height: int, tail: bytes = b"") -> bytes:
    """SOI + a baseline SOF0 claiming width x height + ``tail`` + EOI (no image data)."""
    sof = struct.pack(">BHHB", 8, height, width, 3) + b"\x01\x22\x00\x02\x11\x01\x03\x11\x01"
    return b"\xff\xd8\xff\xc0" + struct.pack(">H", len(sof) + 2) + sof + tail + b"\xff\xd9"


def encode_jpeg(width: int, height: int) -> bytes:
    return cv2.imencode(".jpg", np.full((height, width, 3), 90, np.uint8))[1].tobytes()


SMALL_JPEG = encode_jpeg(64, 48)
PAYLOADS = [SMALL_JPEG, SMALL_JPEG[: len(SMALL_JPEG) // 2], SMALL_JPEG[:4], encode_jpeg(16385, 16),
            encode_jpeg(16, 16385), jpeg_header_only(65535, 65535), jpeg_header_only(16384, 16384),
            jpeg_header_only(0, 10), jpeg_header_only(64, 48), b"\xff\xd8", b"\xff\xd8\xff\xd9", b"\x00",
            b"\xff\xd8\xff\xc0\x00", b"\xff\xd8\xff\xe0\xff\xff" + b"\x00" * 30 + b"\xff\xd9",
            bytes(64 * 48 * 3)]


@st.composite
def frame_payload(draw: st.DrawFn) -> bytes:
    choice = draw(st.integers(0, 4))
    if choice == 0:
        return draw(st.binary(max_size=64))
    if choice == 1:
        return jpeg_header_only(draw(st.integers(0, 65535)), draw(st.integers(0, 65535)),
                                draw(st.binary(max_size=16)))
    return draw(st.sampled_from(PAYLOADS))


@st.composite
def bad_frame(draw: st.DrawFn) -> list[bytes]:
    choice = draw(st.integers(0, 5))
    if choice == 0:
        head = valid_header("frame", draw(st.integers(0, 1000)))
        head.update(format=draw(st.sampled_from(["bgr8", "rgb8"])), width=draw(nasty_int),
                    height=draw(nasty_int))
        header = encode_json(head, True)
    elif choice == 1:
        header = encode_json(draw(mutated_header(["frame"])), draw(st.booleans()))
    elif choice == 2:
        head = valid_header("frame", draw(nasty_int))
        header = encode_json(head, True)
    else:
        header = draw(header_bytes(["frame"] + REQUEST_KINDS))
    parts = [header, draw(frame_payload())]
    n = draw(st.integers(0, 9))
    return parts[:1] if n == 0 else parts + [b"x"] if n == 1 else parts


@dataclass
class GoodTurn:
    text: str
    end: float
    duration: Optional[float]
    from_robot: bool
    speaker: Optional[str]


good_turn = st.builds(GoodTurn, text=good_text, end=stamp, duration=st.none() | st.floats(0.0, 10.0),
                      from_robot=st.booleans(), speaker=st.none() | good_text)


# --- the servers ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def stub_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("onnx")  # only to write the stub bundle
    from stubs.make_stub_bundle import make_stub_bundle

    return make_stub_bundle(tmp_path_factory.mktemp("fuzz") / "stub")


def engine_options(worker: bool) -> EngineOptions:
    # Text alone: faces depend on timing; the dialogue context is what the fuzz is after.
    return EngineOptions.of(seed=0, use_faces="never", worker=worker, warm_up=False)


def recv(sock: zmq.Socket, what: object) -> list[bytes]:
    assert sock.poll(REPLY_TIMEOUT_MS, zmq.POLLIN), f"no reply to {what!r}"
    return sock.recv_multipart()


def same_answer(reply: P.TurnReply, expected: Any) -> None:
    assert reply.from_robot == expected.from_robot
    assert reply.emotion == expected.emotion and reply.expression == expected.expression
    assert set(reply.probabilities) == set(expected.probabilities)
    for label, p in expected.probabilities.items():
        assert abs(reply.probabilities[label] - p) < 1e-6, (label, reply.probabilities, expected)


@dataclass
class Native:
    server: Server
    reference: Engine
    dealer: zmq.Socket
    req: zmq.Socket
    push: zmq.Socket
    ids: Iterator[int] = field(default_factory=lambda: itertools.count(10**12))
    frames_sent: int = 0
    error_replies: int = 0

    def ask(self, sock: zmq.Socket, body: list[bytes]) -> list[bytes]:
        """One request (body without envelope) -> its reply body; exactly one reply is read."""
        sock.send_multipart(body)
        reply = recv(sock, body[:1])
        if sock is self.dealer and body[0] == b"":
            assert reply[0] == b"", reply  # the empty first part was taken as a REQ delimiter
            reply = reply[1:]
        return reply

    def mirror(self, body: list[bytes], reply: P.Message) -> None:
        """Apply to the reference what the server accepted, and check the server's answer."""
        if isinstance(reply, P.Error):
            self.error_replies += 1
            assert reply.code in P.ERROR_CODES and reply.code != P.ERR_INTERNAL, reply
            if reply.code != P.ERR_BAD_TURN:
                return
        msg = P.decode(body, MAX_MESSAGE)  # what the server decoded (it did not refuse it)
        if isinstance(msg, P.Turn):
            duration = msg.duration
            if msg.from_robot and msg.start is None and duration is None:
                duration = 0.0
            try:
                expected = self.reference.on_turn(msg.text, msg.start, msg.end, speaker=msg.speaker,
                                                  from_robot=msg.from_robot, duration=duration,
                                                  person_id=msg.person_id)
            except TurnError:
                assert isinstance(reply, P.Error) and reply.code == P.ERR_BAD_TURN, reply
                return
            assert isinstance(reply, P.TurnReply) and reply.id == msg.id, reply
            same_answer(reply, expected)
        elif isinstance(msg, P.Reset):
            assert isinstance(reply, P.ResetDone) and reply.id == msg.id
            self.reference.reset()

    def internal_errors(self) -> int:
        stats = P.decode(self.ask(self.dealer, P.StatsRequest(next(self.ids)).to_frames()))
        assert isinstance(stats, P.Stats)
        return stats.errors.get(P.ERR_INTERNAL, 0)


@contextlib.contextmanager
def native_server(stub_bundle: Path) -> Iterator[Native]:
    with Engine.from_bundle(stub_bundle, engine_options(True)) as served, \
            Engine.from_bundle(stub_bundle, engine_options(False)) as reference:
        srv = Server(served, ServerOptions(frame_port=0, turn_port=0, poll_ms=20, frame_hwm=10000,
                                           max_message_bytes=MAX_MESSAGE)).start()
        ctx = zmq.Context()
        socks = []
        for kind, port in ((zmq.DEALER, srv.turn_port), (zmq.REQ, srv.turn_port), (zmq.PUSH, srv.frame_port)):
            sock = ctx.socket(kind)
            sock.linger = 0
            sock.connect(f"tcp://127.0.0.1:{port}")
            socks.append(sock)
        socks[1].setsockopt(zmq.REQ_RELAXED, 1)  # a missing reply fails the test, not the socket
        socks[2].sndhwm = 10000
        try:
            yield Native(srv, reference, *socks)
        finally:
            for sock in socks:
                sock.close(linger=0)
            ctx.term()
            srv.stop()


@pytest.fixture(scope="module")
def native(stub_bundle: Path) -> Iterator[Native]:
    with native_server(stub_bundle) as nat:
        assert nat.internal_errors() == 0
        yield nat


@pytest.fixture(scope="module")
def native_frames(stub_bundle: Path) -> Iterator[Native]:
    """A server of its own, so the frame accounting counts this test's messages only."""
    with native_server(stub_bundle) as nat:
        assert nat.internal_errors() == 0
        yield nat


@settings(max_examples=1000, **FUZZ)
@given(bad=st.lists(bad_request(), min_size=1, max_size=3), good=good_turn, use_req=st.booleans())
def test_native_requests_fuzz(native: Native, bad: list[list[bytes]], good: GoodTurn,
                              use_req: bool) -> None:
    internal = native.internal_errors()
    for body in bad:
        sock = native.req if use_req and body else native.dealer
        if not body:
            body = [b""]  # a DEALER cannot send nothing: an empty part reads as a REQ delimiter
        reply_parts = native.ask(sock, body)
        reply = P.decode(reply_parts)  # the server's reply is always well-formed
        if sock is native.dealer and body[0] == b"":
            body = body[1:]
        native.mirror(body, reply)
    turn = P.Turn(id=next(native.ids), text=good.text, end=good.end, duration=good.duration,
                  from_robot=good.from_robot, speaker=good.speaker)
    if turn.duration is None and not turn.from_robot:
        turn.duration = 1.0
    body = turn.to_frames()
    reply = P.decode(native.ask(native.req if use_req else native.dealer, body))
    assert isinstance(reply, P.TurnReply) and reply.id == turn.id, reply
    native.mirror(body, reply)
    assert native.internal_errors() == internal  # none in this example (and none before: it starts at 0)


@settings(max_examples=300, **FUZZ)
@given(frames=st.lists(bad_frame(), min_size=1, max_size=4), good=good_turn)
def test_native_frames_fuzz(native_frames: Native, frames: list[list[bytes]], good: GoodTurn) -> None:
    native = native_frames
    internal = native.internal_errors()
    for parts in frames + [P.Frame(seq=native.frames_sent, stamp=1.0, data=SMALL_JPEG).to_frames()]:
        native.push.send_multipart(parts)
        native.frames_sent += 1
    deadline = time.monotonic() + 10.0
    while True:  # every frame message is either stored or counted as refused, exactly once
        stats = P.decode(native.ask(native.dealer, P.StatsRequest(next(native.ids)).to_frames()))
        assert isinstance(stats, P.Stats)
        refused = sum(v for k, v in stats.errors.items() if k in P.ERROR_CODES) - native.error_replies
        if stats.frames_received + refused >= native.frames_sent or time.monotonic() > deadline:
            break
        time.sleep(0.005)
    assert stats.frames_received + refused == native.frames_sent, stats
    assert stats.errors.get(P.ERR_INTERNAL, 0) == internal, stats.errors
    turn = P.Turn(id=next(native.ids), text=good.text, end=good.end, duration=good.duration or 1.0,
                  from_robot=good.from_robot)
    reply = P.decode(native.ask(native.dealer, turn.to_frames()))
    assert isinstance(reply, P.TurnReply) and reply.id == turn.id, reply  # frames never touch the turns
    native.mirror(turn.to_frames(), reply)


# --- compat mode ------------------------------------------------------------------------------

NUMBERS = [b"1.5", b"0", b"-0", b"1e400", b"-1e400", b"nan", b"inf", b"1_000", b" 2 ", b"0x10", b"",
           b"9" * 5000, b"1717000000.5", b"-3", b"\xd9\xa1", b"1e308", b"-1e308"]
UTTERANCES = [b"", b"   ", b"\t\n", b"hello", b"a\x00b", b"\x1b[31mred", b"\xed\xb2\x80", b"\xff\xfe",
              b"caf\xc3\xa9",
              C.RESET_UTTERANCE.encode(), b"  " + C.RESET_UTTERANCE.encode() + b"\n",
              b"x" * (P.MAX_TEXT_CHARS + 1), "\u2028\ufeff\U0010ffff".encode()]


@st.composite
def compat_part(draw: st.DrawFn, pool: list[bytes]) -> bytes:
    choice = draw(st.sampled_from(["pool"] * 5 + ["text", "binary"]))
    if choice == "binary":
        return draw(st.binary(max_size=24))
    if choice == "text":
        return draw(nasty_text).encode("utf-8", "surrogatepass")
    return draw(st.sampled_from(pool))


COMPAT_POOLS = [[b"vle", b""], UTTERANCES, NUMBERS, NUMBERS, [b"0", b"1", b"2", b"-1", b"true", b"01", b" 1"]]


@st.composite
def compat_request(draw: st.DrawFn) -> list[bytes]:
    """Mostly a valid request with one or two parts replaced; else random parts or part counts."""
    parts = [b"vle", b"hello there", b"5.0", b"1.0", draw(st.sampled_from([b"0", b"1"]))]
    shape = draw(st.sampled_from(["near"] * 6 + ["random", "count"]))
    if shape == "near":
        for _ in range(draw(st.sampled_from([1, 1, 2]))):
            i = draw(st.sampled_from([0, 1, 1, 1, 2, 3, 4]))  # the utterance is what enters the context
            parts[i] = draw(compat_part(COMPAT_POOLS[i]))
    elif shape == "random":
        parts = [draw(compat_part(pool)) for pool in COMPAT_POOLS]
    else:
        parts = (parts + [b"extra"] * 4)[:draw(st.sampled_from([0, 1, 4, 6, 9]))]
    return parts or [b""]


@dataclass
class Compat:
    server: Server
    reference: Engine
    dealer: zmq.Socket
    pub: zmq.Socket
    pending: list[tuple[str, float]] = field(default_factory=list)

    def ask(self, body: list[bytes]) -> list[bytes]:
        self.dealer.send_multipart(body)
        return recv(self.dealer, body)

    def expected(self, body: list[bytes]) -> list[bytes]:
        """The documented compat behaviour applied to the reference engine ("robot" clock)."""
        try:
            req = C.parse_request(body, 0.0)
        except P.MessageError:
            return C.FAIL_REPLY
        if req.utterance.strip() == C.RESET_UTTERANCE:
            self.pending.clear()
            self.reference.reset()
            return C.SILENT_REPLY
        if req.from_robot:
            if not req.utterance.strip():
                return C.FAIL_REPLY
            self.pending.append((req.utterance, req.ts_end))
            return C.SILENT_REPLY
        pending, self.pending = self.pending, []
        if pending:  # its failure is not the human turn's
            with contextlib.suppress(TurnError):
                self.reference.on_turn(" ".join(t for t, _ in pending), None, pending[-1][1],
                                       from_robot=True, duration=0.0)
        try:
            result = self.reference.on_turn(req.utterance, None, req.ts_end, duration=req.duration)
        except TurnError:
            return C.FAIL_REPLY
        return [C.CODE_SUCCESS, (result.expression or "None").encode()]


@pytest.fixture(scope="module")
def compat(stub_bundle: Path) -> Iterator[Compat]:
    ctx = zmq.Context()
    pub, dealer = ctx.socket(zmq.PUB), ctx.socket(zmq.DEALER)
    ports = []
    for sock in (pub, dealer):
        sock.linger = 0
        sock.bind("tcp://127.0.0.1:*")
        ports.append(int(sock.getsockopt_string(zmq.LAST_ENDPOINT).rsplit(":", 1)[1]))
    with Engine.from_bundle(stub_bundle, engine_options(True)) as served, \
            Engine.from_bundle(stub_bundle, engine_options(False)) as reference:
        srv = Server(served, ServerOptions(compat="humanoidvle", robot_frame_port=ports[0],
                                           robot_turn_port=ports[1], compat_clock="robot", poll_ms=20,
                                           max_message_bytes=MAX_MESSAGE)).start()
        try:
            assert dealer.poll(REPLY_TIMEOUT_MS, zmq.POLLOUT), "the server did not connect"
            yield Compat(srv, reference, dealer, pub)
        finally:
            pub.close(linger=0)
            dealer.close(linger=0)
            ctx.term()
            srv.stop()


@settings(max_examples=800, **FUZZ)
@given(bad=st.lists(compat_request(), min_size=1, max_size=3),
       frames=st.lists(frame_payload(), max_size=3), good=good_turn)
def test_compat_fuzz(compat: Compat, bad: list[list[bytes]], frames: list[bytes], good: GoodTurn) -> None:
    internal = compat.server.snapshot()["errors"].get(P.ERR_INTERNAL, 0)
    for payload in frames:
        compat.pub.send(payload)
    for body in bad:
        assert compat.ask(body) == compat.expected(body), body
    body = [b"vle", good.text.encode(), repr(good.end).encode(), repr(good.duration or 1.0).encode(),
            b"1" if good.from_robot else b"0"]
    reply = compat.ask(body)
    assert reply == compat.expected(body)
    assert reply[0] == C.CODE_SUCCESS
    assert compat.server.snapshot()["errors"].get(P.ERR_INTERNAL, 0) == internal



# --- the robot client reading replies ---------------------------------------------------------

REPLY_KINDS = ["info", "turn_result", "reset_done", "stats_result", "error", "utterance_started", "turn"]
OUR_ID = 987_654_321_012  # replaced by the request's id when the reply is sent


@st.composite
def corrupt_reply(draw: st.DrawFn) -> list[bytes]:
    choice = draw(st.sampled_from(["mutated", "mutated", "raw", "binary", "parts"]))
    if choice == "raw":
        return [draw(st.sampled_from(RAW_HEADERS))]
    if choice == "binary":
        return [draw(st.binary(max_size=40))]
    head = {"type": draw(st.sampled_from(REPLY_KINDS)), "v": 1, "id": OUR_ID}
    for _ in range(draw(st.integers(0, 2))):
        head[draw(st.sampled_from(["id", "code", "message", "emotion", "probabilities", "v", "type"]))] = \
            draw(json_value)
    parts = [encode_json(head, draw(st.booleans()))]
    return parts + [b"extra"] if choice == "parts" else parts


@pytest.fixture(scope="module")
def scripted() -> Iterator[tuple[Any, Any]]:
    from scripted_router import ScriptedRouter

    from ugotme.robot_client.link import LinkOptions, NativeLink

    router = ScriptedRouter()
    link = NativeLink(LinkOptions(frame_port=router.frame_port, turn_port=router.port, timeout_s=5.0))
    try:
        yield router, link
    finally:
        link.close()
        router.close()


@settings(max_examples=100, **FUZZ)
@given(replies=st.lists(corrupt_reply(), min_size=1, max_size=3), then_correct=st.booleans())
def test_robot_link_fuzz(scripted: tuple[Any, Any], replies: list[list[bytes]], then_correct: bool) -> None:
    """Whatever the server sends back, the robot's link raises only its typed errors (or returns a
    valid reply), counts what did not decode, and keeps working: frames and the next request."""
    from scripted_router import correct_reply

    from ugotme.runtime.errors import UGotMeError

    router, link = scripted
    corrupt_before = link.replies_corrupt

    def script(msg: P.Message) -> list[list[bytes]]:
        rid = str(getattr(msg, "id")).encode()
        sent = [[p.replace(str(OUR_ID).encode(), rid) for p in reply] for reply in replies]
        return sent + ([correct_reply(msg)] if then_correct else [])

    router.scripts.append(script)
    try:
        reply = link.turn("hello", end=1.0, duration=1.0, timeout_s=5.0 if then_correct else 0.1)
        assert isinstance(reply, P.TurnReply)
    except UGotMeError:
        pass  # CorruptReplyError, RequestError (a valid error reply), RequestTimeout (nothing usable)
    undecodable = 0
    for reply_parts in replies:
        try:
            P.decode(reply_parts)
        except P.MessageError:
            undecodable += 1
    assert link.replies_corrupt - corrupt_before <= len(replies)
    assert link.replies_corrupt - corrupt_before >= min(1, undecodable)
    frames = router.frames
    assert link.send_frame(SMALL_JPEG, 1.0)
    assert isinstance(link.reset(timeout_s=5.0), P.ResetDone)  # stale replies are skipped
    deadline = time.monotonic() + 5.0
    while router.frames == frames and time.monotonic() < deadline:
        time.sleep(0.005)
    assert router.frames > frames
