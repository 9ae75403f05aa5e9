"""HumanoidVLE-compatible mode on real sockets: the robot binds PUB + DEALER (as the paper's
robot-side scripts do), the server connects SUB (conflate) + ROUTER."""

from __future__ import annotations

import time
from typing import Iterator

import cv2
import numpy as np
import pytest
import zmq

from fake_engine import FakeEngine, animation_for
from ugotme.robot_client.compat_robot import CompatRobot, CompatRobotOptions
from ugotme.wire import protocol as P
from ugotme.wire.compat import RESET_UTTERANCE
from ugotme.server.server import Server, ServerOptions

pytestmark = pytest.mark.timeout(60)


@pytest.fixture(scope="module")
def jpeg() -> bytes:
    from skimage import data

    img = np.ascontiguousarray(cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)[::4, ::4])
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()


def wait_for(cond, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def start_server(engine: FakeEngine, robot: CompatRobot, clock: str = "arrival") -> Server:
    return Server(engine, ServerOptions(compat="humanoidvle", robot_host="127.0.0.1",
                                        robot_frame_port=robot.frame_port, robot_turn_port=robot.turn_port,
                                        compat_clock=clock, poll_ms=20)).start()


@pytest.fixture()
def robot() -> Iterator[CompatRobot]:
    rb = CompatRobot(CompatRobotOptions(frame_port=0, turn_port=0, timeout_s=5.0))
    yield rb
    rb.close()


@pytest.fixture()
def engine() -> FakeEngine:
    return FakeEngine()


@pytest.fixture()
def server(engine: FakeEngine, robot: CompatRobot) -> Iterator[Server]:
    srv = start_server(engine, robot)
    yield srv
    srv.stop()


def stream(robot: CompatRobot, engine: FakeEngine, jpeg: bytes, n: int) -> None:
    """Publish until the server has received ``n`` more frames (PUB drops before the SUB joins)."""
    target = engine.stats().frames_received + n
    assert wait_for(lambda: robot.send_frame(jpeg) and engine.stats().frames_received >= target)


def test_human_turn_gets_an_animation(server: Server, robot: CompatRobot, engine: FakeEngine,
                                      jpeg: bytes) -> None:
    stream(robot, engine, jpeg, 20)
    before = time.time()
    reply = robot.send_turn("I am so happy to see you", ts_end=123.0, duration=0.5)
    assert reply.code == b"1" and reply.animation == animation_for("joy")
    call = engine.turn_calls()[-1]
    assert call.start is None and call.duration == 0.5 and not call.from_robot
    assert before <= call.end <= time.time()  # "arrival" clock: the server's receive time
    assert server.snapshot()["frames_received"] >= 20
    assert server.snapshot()["turns_served"] == 1


def test_reply_bytes_on_the_wire(server: Server, robot: CompatRobot) -> None:
    sock = robot._dealer  # the robot's own DEALER, as the reference scripts use it
    assert sock.poll(5000, zmq.POLLOUT)
    sock.send_multipart([b"vle", b"that is gross", b"1717000000.5", b"1.2", b"0"])
    assert sock.poll(5000, zmq.POLLIN)
    assert sock.recv_multipart() == [b"1", animation_for("disgust").encode()]


def test_robot_sentences_are_accumulated_without_inference(server: Server, robot: CompatRobot,
                                                           engine: FakeEngine) -> None:
    assert robot.send_turn("Hello there.", time.time(), 1.0, from_robot=True).animation == ""
    reply = robot.send_turn("How was your day?", time.time(), 1.0, from_robot=True)
    assert (reply.code, reply.animation) == (b"1", "")
    assert engine.turn_calls() == []  # nothing inferred for the robot's own sentences
    human = robot.send_turn("It was great", time.time(), 1.0)
    assert human.animation == animation_for("joy")
    robot_call, human_call = engine.turn_calls()
    assert robot_call.from_robot and robot_call.text == "Hello there. How was your day?"
    assert human_call.context == ["Hello there. How was your day?"]


def test_new_dialogue_resets(server: Server, robot: CompatRobot, engine: FakeEngine) -> None:
    robot.send_turn("I am sad", time.time(), 1.0)
    robot.send_turn("left over robot piece", time.time(), 1.0, from_robot=True)
    reply = robot.reset()
    assert (reply.code, reply.animation) == (b"1", "")
    assert engine.calls[-1].kind == "reset"
    robot.send_turn("wow", time.time(), 1.0)
    last = engine.turn_calls()[-1]
    assert last.context == [] and not any(c.text == "left over robot piece" for c in engine.turn_calls())


@pytest.mark.parametrize("parts, code", [
    ([b"vle", b"hello", b"1.0", b"1.0"], P.ERR_BAD_PARTS),
    ([b"vle", b"hello", b"1.0", b"1.0", b"0", b"extra"], P.ERR_BAD_PARTS),
    ([b"vle", b"\xff\xfehello", b"1.0", b"1.0", b"0"], P.ERR_BAD_ENCODING),
    ([b"vle", b"hello", b"soon", b"1.0", b"0"], P.ERR_BAD_FIELD),
    ([b"vle", b"hello", b"1.0", b"-2", b"0"], P.ERR_BAD_FIELD),
    ([b"vle", b"hello", b"1.0", b"nan", b"0"], P.ERR_BAD_FIELD),
    ([b"vle", b"hello", b"1.0", b"1.0", b"maybe"], P.ERR_BAD_FIELD),
    ([b"vle", b"   ", b"1.0", b"1.0", b"0"], P.ERR_BAD_TURN),
    ([b"vle", b"   ", b"1.0", b"1.0", b"1"], P.ERR_BAD_TURN),  # a blank robot piece: refused at once
    ([b"vle", b"a\x00b", b"1.0", b"1.0", b"0"], P.ERR_BAD_FIELD),  # control characters are refused
    ([b"vle", b"a\x1b[31m", b"1.0", b"1.0", b"1"], P.ERR_BAD_FIELD),
    ([b"vle", b"\xed\xb2\x80", b"1.0", b"1.0", b"1"], P.ERR_BAD_ENCODING),  # an encoded surrogate
    ([b"vle", b"hello", b"1e400", b"1.0", b"0"], P.ERR_BAD_FIELD),
    ([b"vle", b"hello", b"1.0", b"1.0", b"9" * 5000], P.ERR_BAD_FIELD),  # beyond Python's int() digits
])
def test_malformed_requests_fail_and_serving_goes_on(server: Server, robot: CompatRobot,
                                                     parts: list[bytes], code: str) -> None:
    reply = robot.send_raw(parts)
    assert (reply.code, reply.animation) == (b"2", "None")
    assert server.snapshot()["errors"] == {code: 1}
    assert robot.send_turn("happy again", time.time(), 1.0).animation == animation_for("joy")


class RefusesRobotTurns(FakeEngine):
    def on_turn(self, text, start, end, **kw):
        if kw.get("from_robot"):
            from ugotme.runtime.errors import TurnError

            raise TurnError("this engine's prompt needs a speaker name")
        return super().on_turn(text, start, end, **kw)


def test_a_refused_robot_sentence_does_not_fail_the_human_turn(robot: CompatRobot) -> None:
    engine = RefusesRobotTurns()
    srv = start_server(engine, robot)
    try:
        assert robot.send_turn("Hello there.", time.time(), 1.0, from_robot=True).ok
        assert robot.send_turn("I am so happy", time.time(), 1.0).animation == animation_for("joy")
        assert robot.send_turn("still happy", time.time(), 1.0).animation == animation_for("joy")
        assert srv.snapshot()["errors"] == {P.ERR_BAD_TURN: 1} and srv.snapshot()["turns_served"] == 2
        assert engine.turn_calls()[-1].context == ["I am so happy"]  # the pieces were used up once
    finally:
        srv.stop()


def test_bad_frames_are_counted(server: Server, robot: CompatRobot, engine: FakeEngine, jpeg: bytes) -> None:
    stream(robot, engine, jpeg, 1)
    # A conflating SUB keeps only the last part of a multipart message (libzmq): it arrives as
    # one part that is not a JPEG and is counted as a decode error.
    robot._pub.send_multipart([jpeg, b"second part"])
    assert wait_for(lambda: engine.stats().decode_errors == 1)
    robot.send_frame(b"\xff\xd8 not really a jpeg \xff\xd9")
    assert wait_for(lambda: engine.stats().decode_errors == 2)
    stream(robot, engine, jpeg, 1)  # still receiving
    assert robot.send_turn("still here, happy", time.time(), 1.0).ok


def test_robot_disconnects_and_comes_back(engine: FakeEngine, jpeg: bytes) -> None:
    first = CompatRobot(CompatRobotOptions(frame_port=0, turn_port=0, timeout_s=5.0))
    ports = (first.frame_port, first.turn_port)
    srv = start_server(engine, first)
    try:
        stream(first, engine, jpeg, 5)
        assert first.send_turn("happy", time.time(), 1.0).ok
        first.close()
        time.sleep(0.2)
        second = CompatRobot(CompatRobotOptions(frame_port=ports[0], turn_port=ports[1], timeout_s=5.0))
        try:
            stream(second, engine, jpeg, 5)  # the server's SUB reconnected by itself
            assert second.send_turn("angry", time.time(), 1.0).animation == animation_for("anger")
        finally:
            second.close()
    finally:
        srv.stop()


def test_robot_clock_mode_uses_ts_end(engine: FakeEngine, robot: CompatRobot) -> None:
    srv = start_server(engine, robot, clock="robot")
    try:
        robot.send_turn("wow", ts_end=1717000000.25, duration=2.0)
        assert engine.turn_calls()[-1].end == 1717000000.25
    finally:
        srv.stop()


def test_reset_utterance_matches_the_reference() -> None:
    assert RESET_UTTERANCE.encode() == b"ameca starts new dialogue"


def test_compat_with_the_real_engine_on_a_stub_bundle(tmp_path, robot: CompatRobot, jpeg: bytes) -> None:
    pytest.importorskip("onnx")  # only to write the stub bundle
    from stubs.make_stub_bundle import make_stub_bundle
    from ugotme.runtime.engine import Engine, EngineOptions

    with Engine.from_bundle(make_stub_bundle(tmp_path / "stub"), EngineOptions.of(seed=0)) as eng:
        srv = start_server(eng, robot)  # type: ignore[arg-type]
        try:
            assert wait_for(lambda: robot.send_frame(jpeg) and eng.stats().frames_received >= 3)
            assert robot.send_turn("Hello, I am Ameca.", time.time(), 1.0, from_robot=True).animation == ""
            reply = robot.send_turn("I am so happy", time.time(), 1.0, timeout_s=60.0)
            assert reply.ok and reply.animation.startswith("Chat Expressions.dir/Chat_G2_")
            assert eng.stats().robot_turns == 1
            assert robot.reset().ok
        finally:
            srv.stop()


def test_server_restarted_while_the_robot_publishes(robot: CompatRobot, jpeg: bytes) -> None:
    first = FakeEngine()
    srv = start_server(first, robot)
    try:
        stream(robot, first, jpeg, 5)
        assert robot.send_turn("happy", time.time(), 1.0).ok
    finally:
        srv.stop()
    for _ in range(5):
        robot.send_frame(jpeg)  # nobody listening: PUB drops them
    second = FakeEngine()
    srv = start_server(second, robot)
    try:
        stream(robot, second, jpeg, 5)
        assert robot.send_turn("so sad", time.time(), 1.0).animation == animation_for("sadness")
    finally:
        srv.stop()


def test_robot_cli_as_a_humanoidvle_robot(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    import json
    import socket

    from ugotme.cli import main

    ports = []
    for _ in range(2):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
    script = tmp_path / "turns.jsonl"
    script.write_text("\n".join(json.dumps(t) for t in [
        {"at": 0.5, "text": "Hello!", "robot": True},
        {"at": 1.0, "text": "that is gross", "duration": 0.5},
        {"at": 1.2, "reset": True}]) + "\n")
    engine = FakeEngine()
    srv = Server(engine, ServerOptions(compat="humanoidvle", robot_frame_port=ports[0],
                                       robot_turn_port=ports[1], poll_ms=20)).start()
    try:
        code = main(["robot", "--compat-robot", "--frame-port", str(ports[0]), "--turn-port", str(ports[1]),
                     "--source", "scene", "--width", "320", "--height", "180", "--turns", str(script),
                     "--timeout", "5"])
    finally:
        srv.stop()
    assert code == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert [(r["code"], r["expression"]) for r in rows] == [("1", ""), ("1", animation_for("disgust")), ("1", "")]
    assert engine.stats().frames_decoded > 0
