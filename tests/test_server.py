"""Native server on real sockets (127.0.0.1, free ports) with a fake engine: round trips, order,
reset, robot turns, malformed input, reconnects, restarts, CURVE, bind policy, signals."""

from __future__ import annotations

import json
import logging
import os
import signal
import threading
import time
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
import pytest
import zmq

from fake_engine import FakeEngine
from ugotme.robot_client.link import LinkOptions, NativeLink, RequestError, RequestTimeout
from ugotme.wire import protocol as P
from ugotme.wire.security import ClientCurve, SecurityError, generate_keys
from ugotme.server.server import Server, ServerOptions, run_until_signal

pytestmark = pytest.mark.timeout(60)


@pytest.fixture(scope="module")
def jpeg() -> bytes:
    from skimage import data

    img = cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)[::4, ::4]
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img), [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buf.tobytes()


@pytest.fixture()
def engine() -> FakeEngine:
    return FakeEngine()


@pytest.fixture()
def server(engine: FakeEngine) -> Iterator[Server]:
    srv = Server(engine, ServerOptions(frame_port=0, turn_port=0, poll_ms=20,
                                       max_message_bytes=1 << 20)).start()
    yield srv
    srv.stop()


def link_to(srv: Server, **kw: object) -> NativeLink:
    kw.setdefault("timeout_s", 5.0)
    return NativeLink(LinkOptions(frame_port=srv.frame_port, turn_port=srv.turn_port,
                                  **kw))  # type: ignore[arg-type]


@pytest.fixture()
def link(server: Server) -> Iterator[NativeLink]:
    lk = link_to(server)
    yield lk
    lk.close()


def wait_for(cond, timeout: float = 5.0, step: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step)
    return cond()


def push(link: NativeLink, *args: object, **kw: object) -> bool:
    """send_frame, retried while the PUSH connection is not up yet (IMMEDIATE drops until then)."""
    return wait_for(lambda: link.send_frame(*args, **kw))  # type: ignore[arg-type]


def send_frames(link: NativeLink, jpeg: bytes, n: int, t0: float, dt: float = 0.04) -> None:
    for i in range(n):
        assert push(link, jpeg, t0 + i * dt)


def test_describe_handshake(link: NativeLink, engine: FakeEngine) -> None:
    info = link.describe()
    assert info.protocol_version == P.PROTOCOL_VERSION and info.mode == "native"
    assert info.bundle_version == engine.bundle_version
    assert info.untrained_components == ["fusion"]
    assert "jpeg" in info.frame_formats and not info.secure


def test_turn_round_trip_uses_the_turns_frames(link: NativeLink, engine: FakeEngine, jpeg: bytes) -> None:
    t0 = 1000.0
    send_frames(link, jpeg, 30, t0)  # stamps 1000.00 .. 1001.16
    assert wait_for(lambda: engine.stats().frames_decoded == 30)
    reply = link.turn("I am so happy today!", end=t0 + 1.0, start=t0 + 0.5, speaker="Ann")
    assert reply.emotion == "joy"
    assert reply.expression == "Chat Expressions.dir/Chat_G2_Happy_1.project"
    assert reply.frames_in_window == 13 and reply.used_faces
    assert set(reply.probabilities) == {"neutral", "surprise", "fear", "sadness", "joy", "disgust", "anger"}
    assert reply.untrained_components == ["fusion"] and reply.bundle_version == "fake-1"
    assert reply.timings["server_ms"] >= reply.timings["queue_ms"] >= 0.0
    call = engine.turn_calls()[-1]
    assert (call.start, call.end, call.speaker) == (t0 + 0.5, t0 + 1.0, "Ann")
    stats = link.stats()
    assert stats.frames_received == 30 and stats.frames_decoded == 30
    assert stats.frames_dropped <= link.frames_dropped  # the robot's drops (HWM) show up as seq gaps
    assert stats.turns_served == 1 and stats.latency_ms["count"] == 1.0
    assert stats.latency_ms["p50"] > 0.0


def test_raw_frames_and_wrong_raw_size(link: NativeLink, engine: FakeEngine) -> None:
    img = np.zeros((4, 6, 3), np.uint8)
    assert push(link, img.tobytes(), 1.0, "bgr8", 6, 4)
    assert wait_for(lambda: engine.stats().frames_decoded == 1)
    assert push(link, img.tobytes()[:-3], 1.0, "rgb8", 6, 4)  # counted, dropped
    assert wait_for(lambda: link.stats().errors.get(P.ERR_BAD_FRAME) == 1)


def test_robot_turns_enter_the_context(link: NativeLink, engine: FakeEngine) -> None:
    r = link.turn("Hello, I am Ameca. How was your day?", end=5.0, from_robot=True)
    assert r.from_robot and r.emotion is None and r.expression is None
    h = link.turn("It was great!", end=7.0, duration=1.5)
    assert h.emotion == "joy"
    assert engine.turn_calls()[-1].context == ["Hello, I am Ameca. How was your day?"]
    assert engine.turn_calls()[-1].duration == 1.5
    assert link.stats().latency_ms["count"] == 1.0  # robot turns stay out of the latency window


def _dealer(srv: Server, ctx: zmq.Context, kind: int = zmq.DEALER) -> zmq.Socket:
    sock = ctx.socket(kind)
    sock.linger = 0
    sock.connect(f"tcp://127.0.0.1:{srv.turn_port}")
    return sock


def _recv(sock: zmq.Socket, timeout_ms: int = 5000) -> P.Message:
    assert sock.poll(timeout_ms, zmq.POLLIN), "no reply"
    return P.decode(sock.recv_multipart())


def test_pipelined_turns_and_reset_are_answered_in_order(server: Server, engine: FakeEngine) -> None:
    engine.turn_delay_s = 0.05
    ctx = zmq.Context()
    sock = _dealer(server, ctx)
    try:
        msgs: list[P.Message] = [P.Turn(id=i, text=f"sad story {i}", end=float(i), duration=1.0) for i in range(1, 6)]
        msgs.insert(3, P.Reset(id=100))
        for m in msgs:
            sock.send_multipart(m.to_frames())
        replies = [_recv(sock) for _ in msgs]
        assert [r.id for r in replies] == [m.id for m in msgs]  # type: ignore[attr-defined]
        assert isinstance(replies[3], P.ResetDone)
        assert all(r.emotion == "sadness" for r in replies if isinstance(r, P.TurnReply))
        kinds = [c.kind for c in engine.calls]
        assert kinds == ["turn", "turn", "turn", "reset", "turn", "turn"]
        assert engine.turn_calls()[3].context == []  # the reset cleared the dialogue
        assert engine.turn_calls()[4].context == ["sad story 4"]
    finally:
        sock.close()
        ctx.term()


def test_utterance_start_is_answered_at_once_and_forwarded(server: Server, engine: FakeEngine) -> None:
    """The hint is not queued behind a turn in flight: its ack overtakes the turn's reply."""
    engine.turn_delay_s = 0.3
    ctx = zmq.Context()
    sock = _dealer(server, ctx)
    try:
        sock.send_multipart(P.Turn(id=1, text="long story", end=1.0, duration=1.0).to_frames())
        sock.send_multipart(P.UtteranceStart(id=2, stamp=1.5, person_id="ann").to_frames())
        replies = [_recv(sock) for _ in range(2)]
        assert [(type(r), r.id) for r in replies] == [(P.UtteranceStarted, 2), (P.TurnReply, 1)]
        hints = [c for c in engine.calls if c.kind == "utterance_start"]
        assert [(c.start, c.speaker) for c in hints] == [(1.5, "ann")]
    finally:
        sock.close()
        ctx.term()


def test_turn_partial_is_answered_at_once_and_forwarded(server: Server, engine: FakeEngine) -> None:
    """An interim transcript overtakes the turn in flight; an invalid one is a bad_field error."""
    engine.turn_delay_s = 0.3
    ctx = zmq.Context()
    sock = _dealer(server, ctx)
    try:
        sock.send_multipart(P.Turn(id=1, text="long story", end=1.0, duration=1.0).to_frames())
        sock.send_multipart(P.TurnPartial(id=2, text="next one", stamp=1.5, speaker="Ann").to_frames())
        sock.send_multipart(P.TurnPartial(id=3, text="   ", stamp=1.6).to_frames())
        replies = [_recv(sock) for _ in range(3)]
        assert [(type(r), r.id) for r in replies] == [(P.PartialReceived, 2), (P.Error, 3), (P.TurnReply, 1)]
        assert replies[1].code == P.ERR_BAD_FIELD
        partials = [c for c in engine.calls if c.kind == "partial"]
        assert [(c.text, c.speaker) for c in partials] == [("next one", "Ann")]
    finally:
        sock.close()
        ctx.term()


def test_frames_keep_flowing_during_inference(server: Server, engine: FakeEngine, jpeg: bytes) -> None:
    engine.turn_delay_s = 1.0
    ctx = zmq.Context()
    sock = _dealer(server, ctx)
    lk = link_to(server)
    try:
        sock.send_multipart(P.Turn(id=1, text="wow", end=1.0, duration=1.0).to_frames())
        time.sleep(0.2)  # the worker is now inside on_turn
        before = engine.stats().frames_received
        send_frames(lk, jpeg, 10, 2000.0)
        assert wait_for(lambda: engine.stats().frames_received == before + 10, timeout=0.7)
        assert not sock.poll(0, zmq.POLLIN)  # ... while the turn is still being answered
        assert isinstance(_recv(sock), P.TurnReply)
        assert "ugotme-frames" in engine.frame_threads
    finally:
        lk.close()
        sock.close()
        ctx.term()


def _j(**head: object) -> list[bytes]:
    return [json.dumps(head).encode()]


# (request body, error code, the id the error carries: a valid id once the header is a JSON object)
MALFORMED = [
    ([b"{not json"], P.ERR_BAD_JSON, None),
    ([b"\xc3\x28\xa0\xa1"], P.ERR_BAD_ENCODING, None),
    (_j(type="warp", v=1, id=1), P.ERR_UNKNOWN_TYPE, 1),
    (_j(type="reset", v=1, id=2) + [b"extra part"], P.ERR_BAD_PARTS, 2),
    (_j(type="turn", v=1, id=3, text="hi"), P.ERR_BAD_FIELD, 3),
    (_j(type="turn", v=7, id=4, text="hi", end=1), P.ERR_BAD_VERSION, 4),
    (_j(type="turn", v=1, id=5, text="   ", end=1, from_robot=False), P.ERR_BAD_TURN, 5),
    (_j(type="turn", v=1, id=5, text="hi", end=1, duration=1), P.ERR_BAD_FIELD, 5),  # from_robot required
    (_j(type="info", v=1), P.ERR_UNKNOWN_TYPE, None),  # not a request: refused before its keys
    (P.ResetDone(id=6).to_frames(), P.ERR_UNKNOWN_TYPE, 6),  # a reply type is not a request
    (_j(type="reset", v=1, id=7) + [b"x" * (1 << 20)], P.ERR_OVERSIZED, None),  # before parsing
    ([b'{"type":[],"v":1,"id":5}'], P.ERR_UNKNOWN_TYPE, 5),  # a type that is not a string
    ([b'{"type":{},"v":1,"id":5}'], P.ERR_UNKNOWN_TYPE, 5),
    ([b'{"type":"stats","v":1,"id":18446744073709551616}'], P.ERR_BAD_FIELD, None),  # 2**64
    ([b'{"type":"stats","v":1,"id":-3}'], P.ERR_BAD_FIELD, None),
    ([b'{"type":"turn","v":1,"id":8,"text":"a","end":1' + b"0" * 400 + b',"from_robot":true}'],
     P.ERR_BAD_FIELD, 8),  # an integer beyond the float range
    (_j(type="turn", v=1, id=9, text="Nice to meet you \udc80 too.", end=1, from_robot=True),
     P.ERR_BAD_FIELD, 9),  # a lone surrogate (a valid JSON escape)
    (_j(type="turn", v=1, id=10, text="nul\x00", end=1, from_robot=True), P.ERR_BAD_FIELD, 10),
    ([], P.ERR_BAD_PARTS, None),  # identity only: sent as one empty part (read as a REQ delimiter)
]


def test_malformed_requests_get_error_replies_and_serving_goes_on(server: Server) -> None:
    ctx = zmq.Context()
    sock = _dealer(server, ctx)
    try:
        for parts, code, rid in MALFORMED:
            sock.send_multipart(parts or [b""])
            reply_parts = sock.recv_multipart() if sock.poll(5000, zmq.POLLIN) else None
            assert reply_parts is not None, f"no reply to {parts!r}"
            reply = P.decode(reply_parts[1:] if not parts else reply_parts)  # the delimiter echoed
            assert isinstance(reply, P.Error), parts
            assert reply.code == code, (parts, reply)
            assert reply.id == rid, (parts, reply)
        sock.send_multipart(P.Turn(id=42, text="how are you?", end=1.0, duration=1.0).to_frames())
        reply = _recv(sock)
        assert isinstance(reply, P.TurnReply) and reply.id == 42
        sock.send_multipart(P.StatsRequest(id=43).to_frames())
        stats = _recv(sock)
        assert isinstance(stats, P.Stats)
        assert sum(stats.errors.values()) == len(MALFORMED) and P.ERR_INTERNAL not in stats.errors
        assert stats.turns_failed == 1 and stats.turns_served == 1
    finally:
        sock.close()
        ctx.term()


def test_req_socket_envelope_is_echoed(server: Server) -> None:
    ctx = zmq.Context()
    sock = _dealer(server, ctx, zmq.REQ)
    try:
        sock.send_multipart(P.Describe(id=9).to_frames())
        info = _recv(sock)
        assert isinstance(info, P.Info) and info.id == 9
    finally:
        sock.close()
        ctx.term()


def test_malformed_frames_are_counted_and_dropped(server: Server, engine: FakeEngine, jpeg: bytes) -> None:
    ctx = zmq.Context()
    push = ctx.socket(zmq.PUSH)
    push.linger = 0
    push.connect(f"tcp://127.0.0.1:{server.frame_port}")
    lk = link_to(server)
    try:
        good = P.Frame(seq=0, stamp=1.0, data=jpeg).to_frames()
        bad = [
            [b"{oops", jpeg],  # bad JSON
            [good[0]],  # wrong number of parts
            [good[0], jpeg, b"third"],
            P.Reset(id=1).to_frames(),  # not a frame
            [good[0], jpeg[: len(jpeg) // 2]],  # truncated JPEG
            [good[0], b"\xff\xd8" + b"\x00" * 100 + b"\xff\xd9"],  # corrupt JPEG
            [json.dumps({"type": "frame", "v": 1, "seq": 2, "stamp": 1.0, "frame_id": "cam",
                         "format": "bgr8", "width": 4, "height": 4}).encode(), b"x" * 47],  # wrong raw size
            [json.dumps({"type": "frame", "v": 1, "seq": 2**64, "stamp": 1.0, "frame_id": "cam",
                         "format": "jpeg"}).encode(), jpeg],  # seq beyond 64 bits
            [json.dumps({"type": "frame", "v": 1, "seq": 2, "stamp": 1.0, "frame_id": "cam"}).encode(),
             jpeg],  # format is required
            [b'{"type":[],"v":1,"seq":2}', jpeg],  # a type that is not a string
        ]
        for parts in bad:
            push.send_multipart(parts)
        push.send_multipart(P.Frame(seq=3, stamp=2.0, data=jpeg).to_frames())
        assert wait_for(lambda: engine.stats().frames_decoded == 1 and engine.stats().decode_errors == 2)
        stats = lk.stats()
        assert stats.frames_received == 3  # two corrupt JPEGs stored, found at decode; one good
        assert stats.decode_errors == 2 + 1  # engine's two + the wrong raw size refused at push
        assert stats.errors == {P.ERR_BAD_JSON: 1, P.ERR_BAD_PARTS: 2, P.ERR_UNKNOWN_TYPE: 2,
                                P.ERR_BAD_FRAME: 1, P.ERR_BAD_FIELD: 2}
        # the wire refused the malformed headers; the frame content (raw size) is judged once, by
        # the engine's frame check where the frame enters: offered there, and refused
        assert stats.engine["frames_received"] == 4
    finally:
        lk.close()
        push.close()
        ctx.term()


def test_sequence_gaps_are_counted_as_dropped(link: NativeLink, jpeg: bytes) -> None:
    for seq in (0, 1, 2, 6, 7, 0, 1):  # 3 missing, then a sender restart (seq back to 0)
        assert push(link, jpeg, 1.0 + seq, seq=seq)
    assert wait_for(lambda: link.stats().frames_received == 7)
    assert link.stats().frames_dropped == 3


def test_a_sequence_jump_no_stream_makes_is_a_restart_not_drops() -> None:
    from ugotme.server.stats import MAX_SEQ_GAP, ServerStats

    stats = ServerStats()
    for seq in (0, 2, 2 + MAX_SEQ_GAP + 1, P.INT_MAX, 5, 5 + MAX_SEQ_GAP):  # two jumps, two real gaps
        stats.frame("cam", seq)
    assert stats.frames_dropped == 1 + (MAX_SEQ_GAP - 1)
    assert stats.frames_dropped <= P.INT_MAX and stats.frames_received == 6


def test_client_disconnects_and_comes_back(server: Server, jpeg: bytes) -> None:
    first = link_to(server)
    assert first.turn("happy", end=1.0, duration=1.0).emotion == "joy"
    first.close()
    second = link_to(server)
    try:
        send_frames(second, jpeg, 5, 10.0)
        assert second.turn("angry now", end=11.0, duration=1.0).emotion == "anger"
        assert wait_for(lambda: second.stats().frames_received == 5)
    finally:
        second.close()


def test_server_restarted_while_the_robot_streams(jpeg: bytes) -> None:
    from ugotme.robot_client.streamer import FrameStreamer, StreamOptions

    engine1 = FakeEngine()
    srv = Server(engine1, ServerOptions(frame_port=0, turn_port=0, poll_ms=20)).start()
    ports = (srv.frame_port, srv.turn_port)
    lk = link_to(srv)
    image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)

    class Still:
        def read(self) -> np.ndarray:
            return image

        def close(self) -> None:
            pass

    streamer = FrameStreamer(Still(), lambda buf, stamp, w, h: lk.send_frame(buf, stamp, "jpeg", w, h),
                             StreamOptions(fps=50)).start()
    try:
        assert wait_for(lambda: engine1.stats().frames_received >= 10)
        assert lk.turn("happy", end=time.time(), duration=1.0).emotion == "joy"
        srv.stop()
        time.sleep(0.3)  # the robot keeps streaming into the void (frames dropped, counted)
        engine2 = FakeEngine()
        srv = Server(engine2, ServerOptions(frame_port=ports[0], turn_port=ports[1], poll_ms=20)).start()
        assert wait_for(lambda: engine2.stats().frames_received >= 10)
        reply = None
        for _ in range(5):  # a request sent into the old connection may be lost: retry
            try:
                reply = lk.turn("wow, you are back", end=time.time(), duration=0.5, timeout_s=2.0)
                break
            except RequestTimeout:
                continue
        assert reply is not None and reply.emotion == "surprise" and reply.frames_in_window > 0
        assert streamer.running
        assert lk.frames_dropped + streamer.stats.frames_dropped >= 1
    finally:
        streamer.stop()
        lk.close()
        srv.stop()


@pytest.fixture(scope="module")
def keys(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("keys")
    written = generate_keys(out, clients=("robot",))
    assert all(p.is_file() for p in written)
    stranger = tmp_path_factory.mktemp("stranger")
    generate_keys(stranger, clients=("robot",))
    return out


def test_keys_are_text_certificates(keys: Path) -> None:
    secret = (keys / "client_secrets" / "robot.key_secret").read_text()
    assert "curve" in secret and "secret-key" in secret
    assert (keys / "clients" / "robot.key").read_text().count("secret-key") == 0
    assert oct((keys / "server.key_secret").stat().st_mode & 0o777) == "0o600"


def test_curve_accepts_known_clients_and_rejects_others(keys: Path, jpeg: bytes) -> None:
    engine = FakeEngine()
    srv = Server(engine, ServerOptions(frame_port=0, turn_port=0, curve_dir=keys, poll_ms=20)).start()
    good = link_to(srv, curve=ClientCurve.from_dir(keys, "robot"))
    stranger = ClientCurve.from_dir(keys.parent / next(p.name for p in keys.parent.iterdir()
                                                        if p.name.startswith("stranger")), "robot")
    bad = link_to(srv, curve=ClientCurve(stranger.public, stranger.secret, good.options.curve.server_public))
    plain = link_to(srv)
    try:
        info = good.describe()
        assert info.secure
        send_frames(good, jpeg, 3, 1.0)
        assert good.turn("happy", end=2.0, duration=1.0).emotion == "joy"
        with pytest.raises(RequestTimeout):
            bad.describe(timeout_s=1.0)
        with pytest.raises(RequestTimeout):
            plain.describe(timeout_s=1.0)
        assert not bad.send_frame(jpeg, 1.0)  # never connected: dropped at the robot, counted
        assert engine.stats().frames_received == 3
    finally:
        for lk in (good, bad, plain):
            lk.close()
        srv.stop()


def test_non_loopback_bind_needs_keys_or_insecure(keys: Path, caplog: pytest.LogCaptureFixture) -> None:
    with pytest.raises(SecurityError, match="--insecure"):
        Server(FakeEngine(), ServerOptions(host="0.0.0.0", frame_port=0, turn_port=0)).start()
    with caplog.at_level(logging.WARNING, logger="ugotme.wire.security"):
        srv = Server(FakeEngine(), ServerOptions(host="0.0.0.0", frame_port=0, turn_port=0,
                                                 insecure=True, poll_ms=20)).start()
        srv.stop()
    assert any("WITHOUT authentication" in r.message for r in caplog.records)
    srv = Server(FakeEngine(), ServerOptions(host="0.0.0.0", frame_port=0, turn_port=0, curve_dir=keys,
                                             poll_ms=20)).start()
    srv.stop()


def test_untrained_components_are_logged_at_start(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="ugotme.server.server"):
        srv = Server(FakeEngine(untrained=("fusion", "face_encoder")),
                     ServerOptions(frame_port=0, turn_port=0, poll_ms=20)).start()
        srv.stop()
    assert any("UNTRAINED" in r.message and "face_encoder" in r.message for r in caplog.records)


def test_sigterm_stops_the_server_gracefully(engine: FakeEngine) -> None:
    srv = Server(engine, ServerOptions(frame_port=0, turn_port=0, poll_ms=20)).start()
    lk = link_to(srv)
    try:
        assert lk.describe().mode == "native"
        threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGTERM)).start()
        t0 = time.monotonic()
        assert run_until_signal(srv, poll_s=0.05) == 0
        assert time.monotonic() - t0 < 30.0
        assert not srv.alive()
        with pytest.raises(RequestTimeout):
            lk.describe(timeout_s=0.3)
    finally:
        lk.close()


def test_error_reply_raises_request_error(link: NativeLink) -> None:
    with pytest.raises(RequestError) as info:
        link.turn("", end=1.0, duration=1.0)
    assert info.value.code == P.ERR_BAD_TURN
    assert link.turn("still serving, happy", end=2.0, duration=1.0).emotion == "joy"


def test_serves_the_real_engine_on_a_stub_bundle(tmp_path: Path, jpeg: bytes) -> None:
    """The runtime Engine behind the server: frames arrive as memoryviews over the received
    messages, turns come back with the 7 probabilities and the bundle's untrained components."""
    pytest.importorskip("onnx")  # only to write the stub bundle
    from stubs.make_stub_bundle import make_stub_bundle
    from ugotme.runtime.engine import Engine, EngineOptions

    bundle = make_stub_bundle(tmp_path / "stub")
    with Engine.from_bundle(bundle, EngineOptions.of(seed=0)) as eng:
        srv = Server(eng, ServerOptions(frame_port=0, turn_port=0, poll_ms=20)).start()
        lk = link_to(srv, timeout_s=60.0)
        try:
            info = lk.describe()
            assert info.bundle_version == eng.bundle_version and info.untrained_components
            raw = np.zeros((48, 64, 3), np.uint8)
            for i in range(5):
                assert push(lk, raw.tobytes(), 10.0 + 0.04 * i, "bgr8", 64, 48)
            assert push(lk, jpeg, 10.3)
            assert wait_for(lambda: eng.stats().frames_received == 6)
            robot = lk.turn("Hi, I am Ameca.", end=9.0, from_robot=True)
            assert robot.emotion is None
            assert lk.utterance_start(9.9).id > 0  # the speech-start hint reaches the engine
            assert lk.turn_partial("I am so happy", 10.2).id > 0
            assert lk.turn_partial("I am so happy to see you", 10.35).id > 0
            assert wait_for(lambda: eng.stats().partials_encoded + eng.stats().partials_superseded == 2)
            reply = lk.turn("I am so happy to see you", end=10.4, start=9.9)
            assert reply.emotion in reply.probabilities and len(reply.probabilities) == 7
            assert abs(sum(reply.probabilities.values()) - 1.0) < 1e-4
            assert reply.untrained_components == eng.untrained_components
            assert reply.frames_in_window == 6 and reply.expression
            assert lk.reset().id > 0
            stats = lk.stats()
            assert stats.frames_received == 6 and stats.engine["frames_received"] == 6
            assert stats.engine["utterance_hints"] == 1 and stats.engine["hints_used"] == 1
            assert stats.engine["partials_received"] == 2
            assert stats.engine["partials_hit"] + stats.engine["partials_missed"] == 1
            assert ("speculative_text" in (reply.note_codes or [])) == (stats.engine["partials_hit"] == 1)
        finally:
            lk.close()
            srv.stop()


def test_a_part_over_the_zmq_limit_drops_only_that_connection(server: Server) -> None:
    """Parts beyond MAXMSGSIZE (4x the message limit) are refused by libzmq itself: the connection
    is dropped without a reply, the DEALER reconnects by itself, and serving goes on."""
    ctx = zmq.Context()
    sock = _dealer(server, ctx)
    try:
        sock.send_multipart([b"x" * (P.ZMQ_MAXMSGSIZE_FACTOR * server.options.max_message_bytes + 1)])
        assert not sock.poll(500, zmq.POLLIN)
        deadline = time.monotonic() + 10
        reply = None
        while reply is None and time.monotonic() < deadline:
            sock.send_multipart(P.Describe(id=77).to_frames())
            if sock.poll(500, zmq.POLLIN):
                reply = P.decode(sock.recv_multipart())
        assert isinstance(reply, P.Info) and reply.id == 77
    finally:
        sock.close()
        ctx.term()


class BrokenEngine(FakeEngine):
    """Fails in ways the engine should not: the server must answer and keep serving."""

    def stats(self):
        raise RuntimeError("stats exploded")

    def on_turn(self, text, start, end, **kw):
        if "explode" in text:
            raise RuntimeError("inference exploded")
        return super().on_turn(text, start, end, **kw)


def test_engine_failures_become_internal_errors() -> None:
    with Server(BrokenEngine(), ServerOptions(frame_port=0, turn_port=0, poll_ms=20)) as srv:
        lk = link_to(srv)
        try:
            with pytest.raises(RequestError) as info:
                lk.stats()
            assert info.value.code == P.ERR_INTERNAL
            with pytest.raises(RequestError) as info:
                lk.turn("please explode", end=1.0, duration=1.0)
            assert info.value.code == P.ERR_INTERNAL and "inference exploded" in str(info.value)
            assert lk.turn("happy again", end=2.0, duration=1.0).emotion == "joy"
            assert srv.stats.errors[P.ERR_INTERNAL] == 2
        finally:
            lk.close()
    with pytest.raises(RuntimeError, match="already started"):
        srv.start()


def test_reply_carries_each_note_as_text_and_code() -> None:
    from ugotme.runtime.notes import Note, NoteCode
    from ugotme.runtime.results import TurnResult
    from ugotme.server.native import reply_from_result

    notes = [Note(NoteCode.NO_NEUTRAL_FOR_PERSON, {"person_id": "ann"}), Note(NoteCode.NO_SPEAKER_FACE)]
    result = TurnResult(turn_id=3, emotion="joy", probabilities={"joy": 1.0}, expression="x", used_faces=False,
                        face_frames=0, frames_in_window=4, frames_skipped=0, from_robot=False,
                        bundle_version="b", untrained_components=[], notes=notes)
    reply = reply_from_result(7, result, 0.5, 2.0)
    back = P.decode(reply.to_frames())
    assert back.note_codes == ["no_neutral_for_person", "no_speaker_face"]
    assert back.notes == [str(n) for n in notes] and "'ann'" in back.notes[0]
