"""Robot client: turn scripts, executors, head turning, frame sources, the camera thread, and the
client against a real server on loopback (fake engine)."""

from __future__ import annotations

import io
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import zmq

from fake_engine import FakeEngine, animation_for
from ugotme.robot_client.compat_robot import parse_reply as parse_compat_reply
from ugotme.robot_client.executor import LOOK_AT, PLAY_SEQUENCE, AmecaExecutor, HeadTurner, LoggingExecutor
from ugotme.robot_client.link import CorruptReplyError, LinkOptions, NativeLink
from ugotme.robot_client.robot import RobotClient
from ugotme.robot_client.scene import HEAD_COLS, HEAD_ROWS, Scene, SceneOptions, load_photo
from ugotme.robot_client.script import ScriptError, ScriptTurn, load_script, parse_line, stdin_turns
from ugotme.robot_client.sources import FolderSource, SceneSource, SourceError, VideoSource, open_source
from ugotme.robot_client.streamer import FrameStreamer, StreamOptions
from ugotme.runtime.errors import UGotMeError
from ugotme.wire import protocol as P
from ugotme.server.server import Server, ServerOptions

pytestmark = pytest.mark.timeout(60)


# --- scripts ----------------------------------------------------------------------------------

def test_script_file(tmp_path: Path) -> None:
    path = tmp_path / "turns.jsonl"
    path.write_text("\n".join([
        "# a comment", "",
        json.dumps({"at": 4.0, "text": "I got the job!", "duration": 1.5, "speaker": "Ann", "direction_deg": 12}),
        json.dumps({"at": 1.0, "text": "Hello!", "robot": True}),
        json.dumps({"at": 6.0, "reset": True}),
    ]), encoding="utf-8")
    turns = load_script(path)
    assert [t.at for t in turns] == [1.0, 4.0, 6.0]
    assert turns[0].robot and turns[1] == ScriptTurn(4.0, "I got the job!", 1.5, "Ann", direction_deg=12.0)
    assert turns[2].reset


@pytest.mark.parametrize("line, match", [
    ("{oops", "not JSON"), ("[1]", "object"), ('{"text": "hi"}', "missing key 'at'"),
    ('{"at": 1, "text": "hi", "colour": "red"}', "unknown keys"), ('{"at": -1, "text": "hi"}', ">= 0"),
    ('{"at": 1, "text": "  "}', "needs 'text'"), ('{"at": "soon", "text": "hi"}', "at: expected a number"),
    ('{"at": 1, "text": "hi", "robot": 1}', "robot: expected true or false"),  # no silent truthiness
    ('{"at": 1, "text": 7}', "text: expected a string"),
])
def test_script_errors_name_the_line(line: str, match: str) -> None:
    with pytest.raises(ScriptError, match=match):
        parse_line(line, "turns.jsonl:3")


def test_stdin_turns() -> None:
    stream = io.StringIO("/partial hello\nhello there\n\n/robot Nice to meet you\n/reset\n/quit\nnever read\n")
    turns = list(stdin_turns(stream, clock_start=100.0, now=lambda: 102.5))
    assert [(t.text, t.robot, t.reset, t.partial, t.at) for t in turns] == [
        ("hello", False, False, True, 2.5), ("hello there", False, False, False, 2.5),
        ("Nice to meet you", True, False, False, 2.5), ("", False, True, False, 2.5)]
    assert [t.human for t in turns] == [False, True, False, False]


# --- executors and the head hook --------------------------------------------------------------

def test_ameca_executor_posts_play_sequence() -> None:
    posted: list[tuple[str, dict]] = []
    ex = AmecaExecutor(lambda method, params: posted.append((method, params)))
    ex.execute(animation_for("joy"), "joy")
    ex.execute("")  # robot turn: nothing to play
    ex.execute("None")  # compat failure
    assert posted == [(PLAY_SEQUENCE, {"path": "Chat Expressions.dir/Chat_G2_Happy_1.project"})]


def test_logging_executor_keeps_history() -> None:
    ex = LoggingExecutor()
    ex.execute("a", "joy")
    assert ex.played == [("a", "joy")]


def test_head_turner_deadband_clip_and_rate() -> None:
    posted: list[dict] = []
    now = [0.0]
    head = HeadTurner(lambda m, p: posted.append({"method": m, **p}), deadband_deg=5.0, max_azimuth_deg=60.0,
                      min_interval_s=0.5, clock=lambda: now[0])
    assert head.on_sound_direction(20.0)
    now[0] = 1.0
    assert not head.on_sound_direction(22.0)  # inside the dead band
    assert not head.on_sound_direction(float("nan"))
    now[0] = 1.2
    assert head.on_sound_direction(-90.0)  # clipped to -60
    now[0] = 1.4
    assert not head.on_sound_direction(30.0)  # too soon after the last command
    assert [p["azimuth_deg"] for p in posted] == [20.0, -60.0]
    assert all(p["method"] == LOOK_AT for p in posted)


# --- sources ----------------------------------------------------------------------------------

def test_folder_source_reads_images_in_order_and_skips_junk(tmp_path: Path) -> None:
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"f{i}.png"), np.full((8, 10, 3), i * 50, np.uint8))
    (tmp_path / "f1b.jpg").write_bytes(b"not an image")
    src = FolderSource(tmp_path, loop=False)
    values = []
    while (img := src.read()) is not None:
        values.append(int(img[0, 0, 0]))
    assert values == [0, 50, 100]
    looped = FolderSource(tmp_path, loop=True)
    assert [int(looped.read()[0, 0, 0]) for _ in range(4)] == [0, 50, 100, 0]
    with pytest.raises(SourceError):
        FolderSource(_empty(tmp_path))


def _empty(tmp_path: Path) -> Path:
    d = tmp_path / "empty"
    d.mkdir()
    return d


def test_video_source(tmp_path: Path) -> None:
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25, (64, 48))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG video")
    for i in range(5):
        writer.write(np.full((48, 64, 3), 40 * i, np.uint8))
    writer.release()
    src = VideoSource(path, loop=False)
    frames = []
    while (img := src.read()) is not None:
        frames.append(img)
    assert len(frames) == 5 and frames[0].shape == (48, 64, 3)
    looped = VideoSource(path, loop=True)
    assert sum(looped.read() is not None for _ in range(8)) == 8


def test_open_source_specs(tmp_path: Path) -> None:
    assert isinstance(open_source("scene", width=320, height=180), SceneSource)
    with pytest.raises(SourceError):
        open_source("camera:notanumber")
    with pytest.raises(SourceError):
        open_source("camera:97")  # no such device here
    with pytest.raises(SourceError):
        open_source("video:" + str(tmp_path / "missing.mp4"))
    with pytest.raises(SourceError):
        open_source("webcam")


def test_scene_is_the_real_photo_with_the_speaker_centred() -> None:
    opts = SceneOptions(sway_px=0.0)
    scene = Scene(opts)
    frame = scene.render(0).copy()
    assert frame.shape == (720, 1280, 3) and frame.dtype == np.uint8
    head = load_photo()[HEAD_ROWS, HEAD_COLS]
    big = cv2.resize(head, None, fx=opts.speaker_scale, fy=opts.speaker_scale, interpolation=cv2.INTER_CUBIC)
    h, w = big.shape[:2]
    x0, y0 = 640 - w // 2, 720 - h - 40
    assert np.array_equal(frame[y0:y0 + h, x0:x0 + w], big)  # the speaker, centred on x
    assert abs((x0 + w / 2) - 640) <= 1
    moving = Scene()
    a, b = moving.render(0).copy(), moving.render(12).copy()
    assert not np.array_equal(a, b)  # slight motion between frames


# --- the camera thread ------------------------------------------------------------------------

def test_streamer_encodes_at_the_set_quality_and_counts_drops() -> None:
    def run(quality: int, accept: bool) -> tuple[list[bytes], FrameStreamer]:
        got: list[bytes] = []

        def send(jpeg: np.ndarray, stamp: float, w: int, h: int) -> bool:
            got.append(jpeg.tobytes())
            return accept

        st = FrameStreamer(SceneSource(SceneOptions(width=320, height=180)), send,
                           StreamOptions(fps=200, quality=quality, max_frames=6)).start()
        st._thread.join(10)
        return got, st

    high, st_high = run(95, True)
    low, st_low = run(30, False)
    assert len(high) == len(low) == 6
    img = cv2.imdecode(np.frombuffer(high[0], np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (180, 320, 3)
    assert sum(map(len, low)) < sum(map(len, high))
    assert st_high.stats.frames_sent == 6 and st_high.stats.frames_dropped == 0
    assert st_low.stats.frames_sent == 0 and st_low.stats.frames_dropped == 6
    with pytest.raises(ValueError):
        FrameStreamer(SceneSource(), lambda *a: True, StreamOptions(quality=0))


# --- the client against a server --------------------------------------------------------------

def test_robot_client_plays_a_script_against_the_server() -> None:
    engine = FakeEngine()
    posted: list[tuple[str, dict]] = []
    transport = lambda method, params: posted.append((method, params))  # noqa: E731
    with Server(engine, ServerOptions(frame_port=0, turn_port=0, poll_ms=20)) as srv:
        link = NativeLink(LinkOptions(frame_port=srv.frame_port, turn_port=srv.turn_port, timeout_s=5.0))
        client = RobotClient(link, SceneSource(SceneOptions(width=320, height=180)), StreamOptions(fps=25),
                             AmecaExecutor(transport), HeadTurner(transport))
        report = client.run([
            ScriptTurn(0.3, "Hello, how are you?", robot=True),
            ScriptTurn(0.8, "I am great, thanks!", duration=0.5, direction_deg=15.0),
            ScriptTurn(0.9, reset=True),
            ScriptTurn(1.2, "that is gross", duration=0.3),
        ])
        link.close()
    assert [o.error for o in report.outcomes] == [None] * 4
    assert report.outcomes[1].reply.emotion == "joy" and report.outcomes[1].reply.frames_in_window > 0
    assert posted == [(LOOK_AT, {"azimuth_deg": 15.0, "elevation_deg": 0.0}),
                      (PLAY_SEQUENCE, {"path": animation_for("joy")}),
                      (PLAY_SEQUENCE, {"path": animation_for("disgust")})]
    assert report.frames_sent > 10 and engine.turn_calls()[1].context == ["Hello, how are you?"]
    assert engine.turn_calls()[2].context == []
    # an utterance_start hint at each human turn's start, which the turn then carries
    hints = [c.start for c in engine.calls if c.kind == "utterance_start"]
    human = [c for c in engine.turn_calls() if not c.from_robot]
    assert len(hints) == 2 and hints == [c.start for c in human]
    assert all(c.end > c.start for c in human)


def test_robot_client_sends_timed_partials_after_the_hint() -> None:
    engine = FakeEngine()
    with Server(engine, ServerOptions(frame_port=0, turn_port=0, poll_ms=20)) as srv:
        link = NativeLink(LinkOptions(frame_port=srv.frame_port, turn_port=srv.turn_port, timeout_s=5.0))
        client = RobotClient(link, SceneSource(SceneOptions(width=320, height=180)), StreamOptions(fps=25))
        report = client.run(load_lines([
            '{"at": 0.9, "text": "I got the job!", "duration": 0.6}',
            '{"at": 0.5, "text": "I got", "partial": true}',
            '{"at": 0.8, "text": "I got the job!", "partial": true}',
        ]))
        link.close()
    assert [o.error for o in report.outcomes] == [None] * 3
    assert [type(o.reply) for o in report.outcomes] == [P.PartialReceived, P.PartialReceived, P.TurnReply]
    kinds = [(c.kind, c.text) for c in engine.calls]
    assert kinds == [("utterance_start", ""), ("partial", "I got"), ("partial", "I got the job!"),
                     ("turn", "I got the job!")]
    with pytest.raises(ScriptError, match="partial"):
        parse_line('{"at": 1.0, "text": "hi", "partial": true, "robot": true}')


def load_lines(lines: list[str]) -> list[ScriptTurn]:
    return sorted((t for t in (parse_line(x) for x in lines) if t is not None), key=lambda t: t.at)


def test_robot_cli_with_a_script(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from ugotme.cli import main

    script = tmp_path / "turns.jsonl"
    script.write_text(json.dumps({"at": 0.5, "text": "wow, amazing", "duration": 0.4}) + "\n")
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"img{i}.jpg"), np.full((60, 80, 3), 90 + i, np.uint8))
    engine = FakeEngine()
    with Server(engine, ServerOptions(frame_port=0, turn_port=0, poll_ms=20)) as srv:
        code = main(["robot", "--frame-port", str(srv.frame_port), "--turn-port", str(srv.turn_port),
                     "--source", f"folder:{tmp_path}", "--turns", str(script), "--timeout", "5"])
    assert code == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert len(rows) == 1
    assert rows[0]["emotion"] == "surprise" and rows[0]["untrained_components"] == ["fusion"]
    assert engine.stats().frames_decoded > 0


# --- corrupt replies --------------------------------------------------------------------------

def _scripted_link(router: "scripted_router.ScriptedRouter") -> NativeLink:  # noqa: F821
    return NativeLink(LinkOptions(frame_port=router.frame_port, turn_port=router.port, timeout_s=5.0))


def test_a_corrupt_reply_is_counted_and_the_right_one_still_read() -> None:
    from scripted_router import ScriptedRouter, correct_reply

    router = ScriptedRouter()
    link = _scripted_link(router)
    try:
        # garbage (no readable id) and a stale reply, then the real one: the request succeeds
        router.scripts.append(lambda m: [[b"\xff\xfe garbage"], [b"{}"], [b'{"type":"info","v":1}'],
                                         P.ResetDone(id=999).to_frames(), correct_reply(m)])
        assert isinstance(link.reset(), P.ResetDone)
        assert link.replies_corrupt == 3
        # a corrupt reply that carries this request's id: it was the answer, the request fails now
        router.scripts.append(lambda m: [[json.dumps({"type": "turn_result", "v": 1, "id": m.id}).encode()]])
        with pytest.raises(CorruptReplyError) as info:
            link.turn("hello", end=1.0, duration=1.0, timeout_s=2.0)
        assert info.value.code == P.ERR_BAD_FIELD and link.replies_corrupt == 4
        # the right id but the wrong type
        router.scripts.append(lambda m: [P.ResetDone(id=m.id).to_frames()])
        with pytest.raises(CorruptReplyError) as info:
            link.turn("hello", end=1.0, duration=1.0)
        assert info.value.code == P.ERR_UNKNOWN_TYPE and link.replies_corrupt == 5
        assert isinstance(link.turn("hello again", end=2.0, duration=1.0), P.TurnReply)  # still serving
    finally:
        link.close()
        router.close()


def test_robot_keeps_streaming_through_corrupt_replies() -> None:
    from scripted_router import ScriptedRouter

    router = ScriptedRouter()
    link = _scripted_link(router)
    client = RobotClient(link, SceneSource(SceneOptions(width=160, height=90)), StreamOptions(fps=25),
                         LoggingExecutor(), timeout_s=2.0, utterance_hints=False)

    def corrupt(m: P.Message) -> list[list[bytes]]:  # the right id, a mistyped key
        return [[b'{"type":"turn_result","v":1,"id":' + str(m.id).encode() + b',"probabilities":7}']]

    router.scripts.extend([corrupt, corrupt])
    try:
        report = client.run([ScriptTurn(0.2, "first", duration=0.2), ScriptTurn(0.4, "second", duration=0.2),
                             ScriptTurn(0.8, "third", duration=0.2)], tail_s=0.3)
    finally:
        link.close()
        router.close()
    assert [o.error is not None for o in report.outcomes] == [True, True, False]
    assert "corrupt reply (bad_field)" in (report.outcomes[0].error or "")
    assert report.replies_corrupt == 2
    assert report.outcomes[2].reply is not None and report.outcomes[2].expression
    assert report.frames_sent >= 15 and router.frames >= 15  # the camera never stopped


def test_compat_robot_counts_corrupt_replies() -> None:
    import threading

    from ugotme.robot_client.compat_robot import CompatReplyError, CompatRobot, CompatRobotOptions

    robot = CompatRobot(CompatRobotOptions(frame_port=0, turn_port=0, timeout_s=5.0))
    replies = [[b"1"], [b"7", b"x"], [b"1", b"\xff\xfe"], [b"1", b"a\x00b"], [b"1", b"ok", b"more"],
               [b"1", b"Chat Expressions.dir/Chat_G2_Happy_1.project"]]
    ctx = zmq.Context()
    server = ctx.socket(zmq.ROUTER)
    server.linger = 0
    server.connect(f"tcp://127.0.0.1:{robot.turn_port}")

    def answer() -> None:  # the server side, one reply per request, as scripted
        for reply in replies:
            if not server.poll(5000, zmq.POLLIN):
                return
            identity = server.recv_multipart()[0]
            server.send_multipart([identity, *reply])

    thread = threading.Thread(target=answer, daemon=True)
    thread.start()
    try:
        for _ in replies[:-1]:
            with pytest.raises(CompatReplyError):
                robot.send_turn("hi", 1.0, 1.0)
        assert robot.replies_corrupt == len(replies) - 1
        assert robot.send_turn("hi", 1.0, 1.0).animation.endswith("Happy_1.project")
    finally:
        thread.join(5.0)
        server.close(linger=0)
        ctx.term()
        robot.close()


def test_compat_reply_parsing() -> None:
    assert parse_compat_reply([b"2", b"None"]).animation == "None"
    assert parse_compat_reply([b"1", b""]).ok
    for bad in ([], [b"1"], [b"", b""], [b"1", b"\xed\xb2\x80"], [b"2", b"x", b"y"]):
        with pytest.raises(UGotMeError):
            parse_compat_reply(bad)
