"""`ugotme infer` on a short recorded clip with timed turns (stub bundle)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

pytest.importorskip("onnx")  # the stub bundle is written with onnx

from stubs.make_stub_bundle import make_stub_bundle
from ugotme.cli import main
from vision_scenes import speaker_scene


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    folder = tmp_path_factory.mktemp("clip")
    path = folder / "clip.avi"
    img, _ = speaker_scene()
    small = cv2.cvtColor(cv2.resize(img, (320, 180), interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2BGR)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (320, 180))
    assert writer.isOpened()
    for i in range(20):  # 2 s at 10 fps
        writer.write(np.roll(small, i, axis=1))
    writer.release()
    return path


def test_infer_prints_one_json_line_per_turn(tmp_path, clip, capsys):
    bundle = make_stub_bundle(tmp_path / "stub")
    turns = tmp_path / "turns.jsonl"
    lines = [{"text": "how are you?", "start": 1.0, "end": 1.9, "speaker": "amy"},
             {"text": "Hello, nice to meet you.", "start": 0.0, "end": 0.5, "from_robot": True},
             {"text": "", "start": 0.6, "end": 0.9},
             {"text": "I am good", "start": 0.6, "end": 0.95}]
    turns.write_text("\n".join(json.dumps(t) for t in lines) + "\n")
    rc = main(["infer", "--bundle", str(bundle), "--video", str(clip), "--turns", str(turns)])
    assert rc == 0
    out = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(out) == 4
    robot, bad, good, last = out  # in order of turn end
    assert robot["from_robot"] and robot["emotion"] is None
    assert bad == {"line": 3, "error": "turn text is empty"}
    assert good["emotion"] is not None and good["frames_in_window"] == 4  # frames at 0.6 .. 0.9 s
    assert last["frames_in_window"] == 10 and set(last["timings"]) >= {"text_encoder_ms", "total_ms"}


def test_infer_reports_bad_input(tmp_path, clip):
    bundle = make_stub_bundle(tmp_path / "stub")
    turns = tmp_path / "turns.jsonl"
    turns.write_text("{not json\n")
    assert main(["infer", "--bundle", str(bundle), "--video", str(clip), "--turns", str(turns)]) == 2
    turns.write_text(json.dumps({"text": "x", "start": 0.5, "end": 1.0}) + "\n")
    with pytest.raises(SystemExit) as exc:  # a missing video is an argument error, found before loading
        main(["infer", "--bundle", str(bundle), "--video", str(tmp_path / "none.avi"), "--turns", str(turns)])
    assert exc.value.code == 2
