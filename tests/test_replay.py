"""`ugotme replay` (server/replay.py) and the input path it shares with `ugotme infer`
(runtime/feed.py): a session recorded from a real server over real sockets, with real faces (the
astronaut scenes, real MTCNN), replays to the same answers through the same bundle, and shows
what changed through another one."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from test_engine import jpeg as encode
from test_server import link_to, push, wait_for
from ugotme.cli import main
from ugotme.runtime.feed import FrameInput, ResetInput, TurnInput, feed
from ugotme.server.recorder import RecordOptions, SessionRecorder, bundle_identity
from ugotme.server.replay import ReplayOptions, replay_sessions
from ugotme.server.server import Server, ServerOptions
from vision_scenes import MTCNN_ROLES, canvas, mtcnn_dir, speaker_scene  # noqa: F401 (fixture)

TURNS = [("I got the job, I am so happy!", 0.0, 0.6), ("What? No way.", 0.8, 1.3),
         ("I am scared of the interview.", 1.5, 2.0)]
HINTED = (0, 2)  # turns whose utterance_start the robot sends (turn 1's faces are encoded at its end)


@pytest.fixture(scope="module")
def bundles(tmp_path_factory: pytest.TempPathFactory, mtcnn_dir: Path) -> tuple[Path, Path]:
    """Two stub bundles with the real MTCNN graphs: A, and B with other weights (seed)."""
    pytest.importorskip("onnx")
    from stubs.make_stub_bundle import make_stub_bundle

    files = {r: mtcnn_dir / f"{r}.onnx" for r in MTCNN_ROLES}
    root = tmp_path_factory.mktemp("bundles")
    return (make_stub_bundle(root / "a", mtcnn_files=files),
            make_stub_bundle(root / "b", mtcnn_files=files, seed=1, bundle_version="0.0.2-stub"))


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory, bundles: tuple[Path, Path]) -> tuple[Path, list]:
    """A live session through bundle A (faces fused: use_faces='always'), recorded ("all")."""
    from ugotme.runtime.engine import Engine, EngineOptions
    from ugotme.server.recorder import engine_options_record

    bundle = bundles[0]
    img, _ = speaker_scene()
    face = encode(cv2.resize(img, (640, 360), interpolation=cv2.INTER_AREA))
    blank = encode(cv2.resize(canvas(), (640, 360)))
    root = tmp_path_factory.mktemp("rec")
    replies = []
    options = EngineOptions.of(use_faces="always", seed=0)
    with Engine.from_bundle(bundle, options) as engine:
        m = engine.manifest
        rec = SessionRecorder(RecordOptions(root, frames="all"),
                              {"server": "test", "engine_options": engine_options_record(options.to_flat())},
                              bundle_identity(bundle, m.bundle_name, m.bundle_version))
        srv = Server(engine, ServerOptions(frame_port=0, turn_port=0, poll_ms=20), observers=[rec],
                     recording=rec.stats).start()
        link = link_to(srv, timeout_s=60.0)
        try:
            n = 0
            for k, (text, start, end) in enumerate(TURNS):
                if k in HINTED:
                    link.utterance_start(start)
                t = start - 0.1
                while t <= end + 0.05:  # the live worker keeps up: each frame processed before the next
                    assert push(link, blank if n % 5 == 4 else face, t)
                    n += 1
                    t += 0.08
                    assert wait_for(lambda n=n: srv.snapshot()["frames_received"] == n)
                    assert engine.wait_idle(60)
                replies.append(link.turn(text, end=end, start=start, speaker="Ann"))
            assert wait_for(lambda: link.stats().recording["turns_written"] == len(TURNS), timeout=20)
        finally:
            link.close()
            srv.stop()
    return root, replies


def test_replay_through_the_same_bundle_gives_the_recorded_answers(
        recording: tuple[Path, list], bundles: tuple[Path, Path], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    root, replies = recording
    assert all(r.used_faces and r.face_frames >= 3 for r in replies)  # real faces entered the fusion
    assert "tail_faces_limited" in replies[1].note_codes  # unhinted: faces encoded at the end, bounded
    sessions, summary = replay_sessions(ReplayOptions(root, bundles[0]))  # vision="live"
    (session,) = sessions
    assert [t.text for t in session.turns] == [t[0] for t in TURNS]
    for diff, reply in zip(session.turns, replies):
        assert diff.error is None and diff.recorded_emotion == reply.emotion == diff.replay_emotion
        assert diff.faces_same and diff.faces_recorded == reply.face_frames == diff.faces_replayed
        assert diff.box_delta_px == 0.0 and diff.expression_agrees and not diff.changed
        assert diff.max_abs_delta is not None and diff.max_abs_delta < 1e-6, diff.max_abs_delta
    assert summary.emotion_agreement == 1.0 and summary.faces_same == len(TURNS) and summary.errors == 0

    out = tmp_path / "replay.json"
    assert main(["replay", str(root), "--bundle", str(bundles[0]), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.count(" same ") == len(TURNS) and "CHANGED" not in text and "summary: human_turns=3" in text
    doc = json.loads(out.read_text())
    assert doc["summary"]["faces_same"] == len(TURNS) and len(doc["sessions"][0]["turns"]) == len(TURNS)
    with capsys.disabled():
        print(f"\nreplay determinism (live): max |delta p| = {summary.max_abs_delta_p:.3g}")


def test_exact_replay_uses_every_window_face_and_says_why_it_differs(
        recording: tuple[Path, list], bundles: tuple[Path, Path]) -> None:
    root, replies = recording
    sessions, summary = replay_sessions(ReplayOptions(root, bundles[0], vision="exact"))
    diffs = sessions[0].turns
    # the unhinted live turn encoded a subset at its end (tail_max_faces); exact uses every face
    bounded = diffs[1]
    assert bounded.live_bounds == ["tail_faces_limited"] and not bounded.faces_same
    assert bounded.faces_recorded == replies[1].face_frames < bounded.faces_replayed
    for k in HINTED:  # the same frames' faces; boxes from whole-frame detection, not the focus region
        assert diffs[k].faces_same and not diffs[k].live_bounds and diffs[k].box_delta_px is not None
    print("exact replay: max |delta p| per turn", [f"{d.max_abs_delta:.3g}" for d in diffs],
          "box delta px", [d.box_delta_px for d in diffs])


def test_replay_through_another_bundle_says_what_changed(recording: tuple[Path, list],
                                                         bundles: tuple[Path, Path]) -> None:
    root, replies = recording
    sessions, summary = replay_sessions(ReplayOptions(root, bundles[1]))
    diffs = sessions[0].turns
    assert summary.max_abs_delta_p > 1e-3  # other weights: other probabilities
    assert all(d.faces_same for d in diffs)  # the same frames and detector: the same faces
    for d, reply in zip(diffs, replies):
        assert d.recorded_emotion == reply.emotion
        assert d.recorded_top == reply.probabilities[reply.emotion] and d.top_delta is not None
        assert d.changed == (d.replay_emotion != reply.emotion or not d.expression_agrees)


def test_pruned_frames_replay_from_text_alone(recording: tuple[Path, list], bundles: tuple[Path, Path],
                                              tmp_path: Path) -> None:
    import shutil

    root, replies = recording
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    assert main(["record-prune", str(copy), "--keep-turns-only"]) == 0
    sessions, summary = replay_sessions(ReplayOptions(copy, bundles[0]))
    assert all(d.faces_replayed == 0 and not d.faces_same for d in sessions[0].turns)
    assert summary.faces_same == 0


def test_feed_is_the_one_input_path(bundles: tuple[Path, Path]) -> None:
    """feed: frames pushed in order, a refused frame skipped, a bad turn reported, a reset applied."""
    from ugotme.runtime.engine import Engine, EngineOptions
    from ugotme.runtime.cli import infer as infer_cli
    from ugotme.server import replay

    assert infer_cli.feed is feed and replay.feed is feed  # `infer` and `replay` feed through it
    img, _ = speaker_scene()
    face = encode(cv2.resize(img, (640, 360), interpolation=cv2.INTER_AREA))
    outcomes: list = []
    with Engine.from_bundle(bundles[0], EngineOptions.of(worker=False, use_faces="always")) as engine:
        items = [FrameInput(face, 0.0, 0), FrameInput(b"", 0.04, 1), FrameInput(face, 0.08, 2),
                 TurnInput("hello there", 0.0, 0.1, tag="a"), TurnInput("", 0.1, 0.2, tag="bad"),
                 ResetInput(), TurnInput("hello there", 0.0, 0.1, tag="b")]
        assert feed(engine, items, outcomes.append) == 2
    a, bad, b = outcomes
    assert a.result is not None and a.result.face_frames == 2 and [f.seq for f in a.result.faces_used] == [0, 2]
    assert bad.result is None and bad.error and bad.turn.tag == "bad"
    # after the reset the context is empty again: the same turn gets the same answer
    assert b.result is not None and np.allclose(list(a.result.probabilities.values()),
                                                list(b.result.probabilities.values()))
