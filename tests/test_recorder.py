"""Session recording (server/recorder.py, session_writer.py, recording_reader.py): the files a real
server writes over real sockets, their permissions, the frames kept per mode, the size cap, torn
tails, a SIGKILLed `ugotme serve --record`, and `ugotme record-prune`."""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import cv2
import pytest

from test_server import link_to, push, wait_for
from ugotme.cli import main
from ugotme.runtime.results import StageTimings, TurnResult
from ugotme.server.observers import DialogueReset, FrameReceived, TurnAnswered
from ugotme.server.recorder import RecordOptions, SessionRecorder
from ugotme.server.recording_format import FRAMES_FILE, INDEX_FILE, SESSION_FILE, TURNS_FILE
from ugotme.server.recording_reader import read_session, session_dirs
from ugotme.server.server import Server, ServerOptions

BUNDLE = {"name": "test", "version": "0", "sha256": "0" * 64}


@pytest.fixture(scope="module")
def stub_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("onnx")  # only to write the stub bundle
    from stubs.make_stub_bundle import make_stub_bundle

    return make_stub_bundle(tmp_path_factory.mktemp("stub") / "bundle")


@pytest.fixture(scope="module")
def jpegs() -> list[bytes]:
    """Eight distinct real JPEGs (the astronaut photo, shifted)."""
    from skimage import data

    img = cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)[::4, ::4]
    out = []
    for i in range(8):
        ok, buf = cv2.imencode(".jpg", cv2.resize(img[i * 4:, :], (128, 128)))
        assert ok
        out.append(buf.tobytes())
    assert len(set(out)) == 8
    return out


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_a_served_session_is_recorded_privately_with_the_turns_frames_only(
        tmp_path: Path, stub_bundle: Path, jpegs: list[bytes]) -> None:
    from ugotme.runtime.engine import Engine, EngineOptions

    root = tmp_path / "rec"
    with Engine.from_bundle(stub_bundle, EngineOptions.of(seed=0)) as engine:
        rec = SessionRecorder(RecordOptions(root, frames="turns"), {"server": "test"}, BUNDLE)
        srv = Server(engine, ServerOptions(frame_port=0, turn_port=0, poll_ms=20), observers=[rec],
                     recording=rec.stats).start()
        link = link_to(srv)
        try:
            for i, data in enumerate(jpegs):  # stamps 10.00 .. 10.28
                assert push(link, data, 10.0 + i * 0.04)
            assert wait_for(lambda: srv.snapshot()["frames_received"] == 8)
            first = link.turn("I am so happy today!", end=10.13, start=10.07, speaker="Ann")  # frames 2, 3
            link.turn("Good to hear.", end=10.15, from_robot=True)  # its end is no hint for 10.23
            link.reset()
            second = link.turn("Oh no, not again.", end=10.29, start=10.23)  # frames 6, 7 (kept across the reset)
            assert wait_for(lambda: link.stats().recording["turns_written"] == 3)
            stats = link.stats().recording
        finally:
            link.close()
            srv.stop()
    assert stats["sessions"] == 2 and stats["frames_written"] == 4 and not stats["frames_capped"]
    assert stats["frames"] == "turns" and stats["dir"] == str(root)
    one, two = session_dirs(root)
    assert _mode(root) == 0o700 and _mode(one) == 0o700 and _mode(two) == 0o700
    for path in (one, two):
        for name in (SESSION_FILE, TURNS_FILE, FRAMES_FILE, INDEX_FILE):
            assert _mode(path / name) == 0o600, (path, name)
    s1, s2 = read_session(one), read_session(two)
    assert s1.torn == 0 and s2.torn == 0
    assert s1.meta["ended_by"] == "reset" and s2.meta["ended_by"] == "stop"
    assert s1.meta["server"] == "test" and s1.meta["stopped_at"] >= s1.meta["started_at"]
    # the frames exactly as sent, only those inside a turn's window
    assert [data for _, data in s1.frame_bytes()] == jpegs[2:4]
    assert [f.stamp for f in s1.frames] == pytest.approx([10.08, 10.12])
    assert [data for _, data in s2.frame_bytes()] == jpegs[6:8]
    human, robot = s1.turns
    assert (human["text"], human["speaker"], human["start"], human["end"]) == ("I am so happy today!", "Ann",
                                                                                10.07, 10.13)
    assert robot["from_robot"] and robot["reply"]["emotion"] is None
    reply = human["reply"]
    assert reply["emotion"] == first.emotion and reply["probabilities"] == first.probabilities
    assert reply["expression"] == first.expression and reply["window"] == [10.07, 10.13]
    assert reply["frames_in_window"] == 2 and reply["faces_used"] == []  # the stub detector finds no face
    assert "no_speaker_face" in reply["note_codes"] and reply["timings"]["total_ms"] > 0
    assert human["bundle"] == BUNDLE and human["answered_at"] >= human["received_at"]
    assert s2.turns[0]["reply"]["probabilities"] == second.probabilities


def _frame(i: int, data: bytes, t0: float = 0.0) -> FrameReceived:
    return FrameReceived(i, t0 + i * 0.04, "jpeg", None, None, data, time.time())


def _turn(text: str, start: float, end: float) -> TurnAnswered:
    result = TurnResult(turn_id=1, emotion="joy", probabilities={"joy": 1.0}, expression="x", used_faces=False,
                        face_frames=0, frames_in_window=0, frames_skipped=0, from_robot=False, bundle_version="b",
                        untrained_components=[], timings=StageTimings(total_ms=1.0), window=(start, end))
    now = time.time()
    return TurnAnswered(text, None, False, start, end, None, None, result, now, now)


def test_the_size_cap_stops_frames_once_and_turns_go_on(tmp_path: Path, jpegs: list[bytes],
                                                        caplog: pytest.LogCaptureFixture) -> None:
    size = len(jpegs[0])
    rec = SessionRecorder(RecordOptions(tmp_path, frames="all", max_bytes=3 * size), {}, BUNDLE)
    with caplog.at_level(logging.WARNING, logger="ugotme.server.recorder"):
        for i in range(20):
            rec.on_frame(_frame(i, jpegs[0]))
        rec.on_turn(_turn("first", 0.0, 1.0))
        rec.on_turn(_turn("second", 1.0, 2.0))
        rec.close()
    stats = rec.stats()
    assert stats["frames_capped"] and stats["turns_written"] == 2
    assert 1 <= stats["frames_written"] <= 4 and stats["frames_not_kept"] == 20 - stats["frames_written"]
    assert sum("no longer kept" in r.message for r in caplog.records) == 1
    (session,) = session_dirs(tmp_path)
    got = read_session(session)
    assert [t["text"] for t in got.turns] == ["first", "second"] and len(got.frames) == stats["frames_written"]


def test_frames_none_keeps_only_turns_and_a_reset_alone_opens_no_session(tmp_path: Path,
                                                                          jpegs: list[bytes]) -> None:
    rec = SessionRecorder(RecordOptions(tmp_path, frames="none"), {}, BUNDLE)
    for i in range(5):
        rec.on_frame(_frame(i, jpegs[i]))
    rec.on_turn(_turn("hello", 0.0, 0.2))
    rec.on_reset(DialogueReset(time.time()))
    rec.close()
    (session,) = session_dirs(tmp_path)
    got = read_session(session)
    assert len(got.turns) == 1 and got.frames == [] and not (session / FRAMES_FILE).exists()


def test_the_reader_tolerates_torn_tails(tmp_path: Path, jpegs: list[bytes]) -> None:
    rec = SessionRecorder(RecordOptions(tmp_path, frames="all"), {}, BUNDLE)
    for i in range(4):
        rec.on_frame(_frame(i, jpegs[i]))
    rec.on_turn(_turn("kept", 0.0, 0.2))
    rec.close()
    (session,) = session_dirs(tmp_path)
    with open(session / TURNS_FILE, "ab") as f:
        f.write(b'{"id": 2, "text": "torn in the midd')
    with open(session / INDEX_FILE, "ab") as f:  # a whole index line for bytes never written, then a torn one
        f.write(json.dumps({"seq": 9, "stamp": 1.0, "fmt": "jpeg", "width": None, "height": None,
                            "offset": sum(map(len, jpegs[:4])), "length": 999, "received_at": 1.0}).encode() + b"\n")
        f.write(b'{"seq": 10, "sta')
    with open(session / FRAMES_FILE, "ab") as f:
        f.write(b"\xff\xd8 partial")
    got = read_session(session)
    assert [t["text"] for t in got.turns] == ["kept"]
    assert [data for _, data in got.frame_bytes()] == jpegs[:4]
    assert got.torn == 3


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_sigkilled_recording_server_leaves_a_readable_session(tmp_path: Path, stub_bundle: Path,
                                                                jpegs: list[bytes]) -> None:
    from ugotme.robot_client.link import LinkOptions, NativeLink

    root = tmp_path / "rec"
    ports = [_free_port(), _free_port()]
    proc = subprocess.Popen([sys.executable, "-m", "ugotme", "serve", "--bundle", str(stub_bundle),
                             "--frame-port", str(ports[0]), "--turn-port", str(ports[1]), "--record", str(root),
                             "--record-frames", "all"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    link = NativeLink(LinkOptions(frame_port=ports[0], turn_port=ports[1], timeout_s=60.0))
    try:
        link.describe()
        t = 0.0
        for k in range(3):
            for i in range(10):
                assert wait_for(lambda: link.send_frame(jpegs[i % 8], t), timeout=10)
                t += 0.04
            link.turn(f"turn {k}", end=t, start=t - 0.2)
        assert wait_for(lambda: link.stats().recording["turns_written"] == 3, timeout=20)
        for i in range(200):  # still streaming when it is killed
            link.send_frame(jpegs[i % 8], t)
            t += 0.04
            if i == 100:
                os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(20) == -signal.SIGKILL
    finally:
        link.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    (session,) = session_dirs(root)
    got = read_session(session)
    assert [turn["text"] for turn in got.turns] == ["turn 0", "turn 1", "turn 2"]
    assert got.meta["stopped_at"] is None  # never closed
    assert got.meta["engine_options"]["seed"] is None and got.meta["bundle"]["sha256"]
    assert len(got.frames) >= 30
    for frame, data in got.frame_bytes():
        assert data in jpegs and frame.fmt == "jpeg"


def test_record_prune_drops_frames_and_keeps_turns(tmp_path: Path, jpegs: list[bytes],
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    for _ in range(2):  # two sessions
        rec = SessionRecorder(RecordOptions(tmp_path, frames="all"), {}, BUNDLE)
        rec.on_frame(_frame(0, jpegs[0]))
        rec.on_turn(_turn("kept", 0.0, 0.2))
        rec.close()
    one, two = session_dirs(tmp_path)
    assert main(["record-prune", str(one)]) == 2  # says what to prune first
    assert (one / FRAMES_FILE).exists()
    assert main(["record-prune", str(one), "--keep-turns-only"]) == 0
    assert not (one / FRAMES_FILE).exists() and not (one / INDEX_FILE).exists() and (two / FRAMES_FILE).exists()
    assert main(["record-prune", str(tmp_path), "--keep-turns-only"]) == 0
    assert str(two) in capsys.readouterr().out
    for path in (one, two):
        got = read_session(path)
        assert got.frames == [] and [t["text"] for t in got.turns] == ["kept"]
        assert got.meta["frames_pruned_at"] > 0 and _mode(path / SESSION_FILE) == 0o600
    with pytest.raises(SystemExit) as missing:  # argparse's error (ugotme/cli_args.py), exit 2
        main(["record-prune", str(tmp_path / "none"), "--keep-turns-only"])
    assert missing.value.code == 2


class _NoHints:
    """An observer without on_utterance (the optional method): it must not be dropped for that."""

    def __init__(self) -> None:
        self.frames = 0

    def on_frame(self, frame: FrameReceived) -> None:
        self.frames += 1

    def on_vision(self, vision: object) -> None:
        pass

    def on_turn(self, turn: TurnAnswered) -> None:
        pass

    def on_reset(self, reset: DialogueReset) -> None:
        pass

    def on_utterance(self, hint: object) -> None:
        pass

    def close(self) -> None:
        pass


def test_utterance_hints_are_recorded_for_observers_that_want_them(tmp_path: Path, stub_bundle: Path,
                                                                   jpegs: list[bytes]) -> None:
    from ugotme.runtime.engine import Engine

    other = _NoHints()
    with Engine.from_bundle(stub_bundle) as engine:
        rec = SessionRecorder(RecordOptions(tmp_path, frames="all"), {}, BUNDLE)
        srv = Server(engine, ServerOptions(frame_port=0, turn_port=0, poll_ms=20), observers=[other, rec],
                     recording=rec.stats).start()
        link = link_to(srv)
        try:
            link.utterance_start(5.0, person_id="ann")
            for i in range(3):
                assert push(link, jpegs[i], 5.0 + i * 0.04)
            link.turn("hello", end=5.1, start=5.0)
            assert wait_for(lambda: link.stats().recording["turns_written"] == 1)
        finally:
            link.close()
            srv.stop()
    assert other.frames == 3  # still told of every frame
    (session,) = session_dirs(tmp_path)
    got = read_session(session)
    assert [(h["start"], h["person_id"]) for h in got.hints] == [(5.0, "ann")]
    assert got.hints[0]["received_at"] <= got.turns[0]["received_at"]
    assert _mode(session / "hints.jsonl") == 0o600


def test_writes_happen_on_the_recorder_thread_only(tmp_path: Path, jpegs: list[bytes],
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    import threading

    from ugotme.server.session_writer import SessionWriter

    writers: list[str] = []
    for name in ("add_frame", "add_turn", "add_hint", "flush_frames", "close"):
        original = getattr(SessionWriter, name)

        def spy(self, *args, _original=original, **kw):  # type: ignore[no-untyped-def]
            writers.append(threading.current_thread().name)
            return _original(self, *args, **kw)
        monkeypatch.setattr(SessionWriter, name, spy)
    rec = SessionRecorder(RecordOptions(tmp_path, frames="all"), {}, BUNDLE)
    from ugotme.server.observers import UtteranceBegan

    rec.on_utterance(UtteranceBegan(0.0, None, time.time()))
    for i in range(5):
        rec.on_frame(_frame(i, jpegs[i]))
    rec.on_turn(_turn("hello", 0.0, 0.2))
    rec.on_reset(DialogueReset(time.time()))
    rec.close()
    assert len(writers) >= 8 and set(writers) == {"ugotme-recorder"}


def test_serve_record_flags(tmp_path: Path) -> None:
    from ugotme.cli import build_parser
    from ugotme.server.cli import serve_options

    def parse(*extra: str):
        return serve_options(build_parser().parse_args(["serve", "--bundle", str(tmp_path), *extra]))

    assert parse().record is None
    opts = parse("--record", str(tmp_path / "rec"), "--record-frames", "all", "--record-max-gb", "0.5")
    assert opts.record == RecordOptions(tmp_path / "rec", frames="all", max_bytes=2**29)
    assert parse("--record", str(tmp_path)).record.frames == "turns"  # the default keeps the turns' frames
    both = parse("--record", str(tmp_path), "--view", "0")  # the recorder and the operator view together
    assert both.record is not None and both.view is not None
    with pytest.raises(SystemExit):  # refused by argparse (ugotme/cli_args.py), before anything loads
        parse("--record", str(tmp_path), "--record-max-gb", "-1")
    with pytest.raises(SystemExit):
        parse("--record", str(tmp_path), "--record-frames", "some")
