"""The observation contract (server/observers.py, runtime/vision/events.py): what a recorder or the
operator view receives, over real sockets and from a real engine's vision worker."""

from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest

from fake_engine import FakeEngine
from test_server import link_to, push, wait_for
from ugotme.server.observers import DialogueReset, FrameReceived, TurnAnswered
from ugotme.server.server import Server, ServerOptions
from vision_scenes import mtcnn_dir  # noqa: F401 (fixture)


class Collector:
    """An observer that keeps everything (thread-safe), and one method that fails when asked."""

    def __init__(self, fail_on: str = "") -> None:
        self.lock = threading.Lock()
        self.events: list[object] = []
        self.closed = 0
        self.fail_on = fail_on

    def _keep(self, kind: str, value: object) -> None:
        if kind == self.fail_on:
            raise RuntimeError("observer broke")
        with self.lock:
            self.events.append(value)

    def on_frame(self, frame: FrameReceived) -> None:
        self._keep("frame", frame)

    def on_vision(self, vision) -> None:
        self._keep("vision", vision)

    def on_turn(self, turn: TurnAnswered) -> None:
        self._keep("turn", turn)

    def on_reset(self, reset: DialogueReset) -> None:
        self._keep("reset", reset)

    def on_utterance(self, hint: object) -> None:
        self._keep("utterance", hint)

    def close(self) -> None:
        self.closed += 1

    def of(self, kind: type) -> list:
        with self.lock:
            return [e for e in self.events if isinstance(e, kind)]


@pytest.fixture(scope="module")
def jpeg() -> bytes:
    from skimage import data

    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)[::4, ::4])
    assert ok
    return buf.tobytes()


def test_observers_see_frames_turns_and_resets_and_a_broken_one_is_dropped(jpeg: bytes) -> None:
    good, broken = Collector(), Collector(fail_on="frame")
    engine = FakeEngine()
    srv = Server(engine, ServerOptions(frame_port=0, turn_port=0, poll_ms=20), observers=[good, broken]).start()
    link = link_to(srv)
    try:
        bad = b"\xff\xd8 not a jpeg"
        for i in range(5):
            assert push(link, jpeg, 10.0 + i * 0.04)
        assert wait_for(lambda: len(good.of(FrameReceived)) == 5)
        assert link.turn_partial("I am so happy", 10.15, speaker="Ann").id > 0  # reaches the engine
        reply = link.turn("I am so happy today!", end=10.2, start=10.0, speaker="Ann")
        link.reset()
        link.send_frame(bad, 11.0, fmt="rgb8", width=4, height=4)  # refused by the engine: not observed
        assert wait_for(lambda: len(good.of(DialogueReset)) == 1)
    finally:
        link.close()
        srv.stop()
    frames = good.of(FrameReceived)
    assert [f.data for f in frames] == [jpeg] * 5
    assert [f.timestamp for f in frames] == [10.0 + i * 0.04 for i in range(5)]
    assert [f.seq for f in frames] == sorted(f.seq for f in frames) and frames[0].fmt == "jpeg"
    (turn,) = good.of(TurnAnswered)
    assert (turn.text, turn.speaker, turn.start, turn.end) == ("I am so happy today!", "Ann", 10.0, 10.2)
    assert turn.result.emotion == reply.emotion and turn.answered_at >= turn.received_at
    assert broken.events == [] and good.closed == 1 and broken.closed == 1
    assert reply.emotion == "joy"  # the broken observer changed nothing for the robot
    assert [(c.text, c.speaker) for c in engine.calls if c.kind == "partial"] == [("I am so happy", "Ann")]


def test_engine_vision_listener_gets_each_processed_frame(tmp_path, mtcnn_dir) -> None:
    pytest.importorskip("onnx")
    from stubs.make_stub_bundle import make_stub_bundle
    from test_engine import jpeg as encode
    from ugotme.runtime.engine import Engine, EngineOptions
    from vision_scenes import MTCNN_ROLES, canvas, speaker_scene

    bundle = make_stub_bundle(tmp_path, mtcnn_files={r: mtcnn_dir / f"{r}.onnx" for r in MTCNN_ROLES})
    img, _ = speaker_scene()
    face = encode(cv2.resize(img, (640, 360), interpolation=cv2.INTER_AREA))
    blank = encode(cv2.resize(canvas(), (640, 360)))
    seen: list = []
    with Engine.from_bundle(bundle, EngineOptions.of(vision_stride="off", focus_every=0)) as eng:
        eng.add_vision_listener(seen.append)
        eng.add_vision_listener(lambda v: 1 / 0)  # dropped after its first failure, the worker goes on
        for i, data in enumerate([face, face, blank, b"\xff\xd8\xff broken"]):
            eng.push_frame(data, i * 0.04, i)
        assert eng.wait_idle(20)
    assert [v.seq for v in seen] == [0, 1, 2, 3]
    assert [v.status for v in seen] == ["OK", "OK", "OK", "DECODE_ERROR"]
    assert seen[0].faces and seen[0].active is not None and (seen[0].width, seen[0].height) == (640, 360)
    assert seen[2].faces == () and seen[2].active is None and seen[3].faces == ()
    assert all(v.focus is None for v in seen)  # whole-frame detection (focus_every=0)
    assert np.isfinite(seen[0].faces[seen[0].active].score)


def test_a_dropped_or_closed_observer_gets_no_more_vision_events() -> None:
    """The engine keeps calling its vision listeners; ObservedEngine stops passing them on to an
    observer that failed once, and to every observer after close()."""
    from ugotme.server.observers import ObservedEngine

    class VisionEngine(FakeEngine):
        def __init__(self) -> None:
            super().__init__()
            self.listeners: list = []

        def add_vision_listener(self, listener) -> None:
            self.listeners.append(listener)

    engine = VisionEngine()
    good, broken = Collector(), Collector(fail_on="vision")
    observed = ObservedEngine(engine, [good, broken])
    broken_calls = []
    broken.on_vision = lambda v: (broken_calls.append(v), 1 / 0)  # type: ignore[method-assign]
    for value in ("a", "b"):
        for listener in engine.listeners:
            listener(value)
    assert good.events == ["a", "b"] and broken_calls == ["a"]
    observed.close()
    for listener in engine.listeners:
        listener("c")
    assert good.events == ["a", "b"] and broken_calls == ["a"]
