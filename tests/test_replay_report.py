"""`ugotme replay` over many sessions and bundles (server/replay_run.py and its report), in this
process and on Ray actors (ugotme/cluster/): labelled turns scored with the metric code `ugotme
eval` uses, agreement with the recording and between bundles, sessions left out with their codes,
Ray answers equal to the in-process ones, a dead worker's session given again; `ugotme eval --ray`
equal to the in-process evaluation. Sessions are recorded from a real Engine through the real
SessionRecorder on stub bundles (no faces: the stub detector finds none)."""

from __future__ import annotations

import importlib.util
import io
import json
import os
import shutil
import signal
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("onnx")  # the stub bundles are written with onnx.helper

from stubs.make_stub_bundle import make_stub_bundle
from ugotme.cli import main
from ugotme.metrics import f1_report
from ugotme.runtime.bundle.manifest import LABELS
from ugotme.server.labels import SKIP, TurnLabel, append_label
from ugotme.server.progress_bar import ProgressBar, progress_bar_for
from ugotme.server.replay_report import report_json
from ugotme.server.replay_run import ReportOptions, run_report
from ugotme.server.replay_tasks import SessionProblem
from ugotme.server.replay_text import format_report

MELD_DIR = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "meld"
DIALOGUES = [
    [("I got the job, I am so happy!", False), ("That is wonderful news.", True), ("What? No way.", False),
     ("I am scared of the interview.", False)],
    [("Hello there, how are you?", False), ("I am fine, thanks.", True), ("I hate this, it is bad.", False)],
    [("Oh my god, really?", False), ("Yes, really.", True), ("Well okay, I feel sad now.", False),
     ("Sorry, I did not know.", False), ("Thanks, you are good.", False)],
]
FRAMES_PER_TURN = 3


@pytest.fixture(scope="module")
def bundles(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Two stub bundles: A, and B with other weights."""
    root = tmp_path_factory.mktemp("bundles")
    return (make_stub_bundle(root / "a"), make_stub_bundle(root / "b", seed=1, bundle_version="0.0.2-stub"))


def _frame(k: int) -> bytes:
    img = np.random.default_rng(k).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def record(root: Path, bundle: Path, dialogues: list) -> list[Path]:
    """Each dialogue a session under ``root``, answered live by ``bundle`` (frames "all")."""
    from ugotme.runtime.engine import Engine, EngineOptions
    from ugotme.server.observers import DialogueReset, FrameReceived, TurnAnswered
    from ugotme.server.recorder import RecordOptions, SessionRecorder, bundle_identity, engine_options_record

    options = EngineOptions.of(seed=0)
    with Engine.from_bundle(bundle, options) as engine:
        m = engine.manifest
        rec = SessionRecorder(RecordOptions(root, frames="all"),
                              {"server": "test", "engine_options": engine_options_record(options.to_flat())},
                              bundle_identity(bundle, m.bundle_name, m.bundle_version))
        t, seq = 0.0, 0
        for dialogue in dialogues:
            for text, robot in dialogue:
                start = t
                for _ in range(FRAMES_PER_TURN):
                    data = _frame(seq)
                    engine.push_frame(data, t, seq)
                    rec.on_frame(FrameReceived(seq, t, "jpeg", None, None, data, time.time()))
                    assert engine.wait_idle(30)
                    seq += 1
                    t += 0.1
                asked = time.time()
                result = engine.on_turn(text, start, t, speaker="Ann", from_robot=robot)
                rec.on_turn(TurnAnswered(text, "Ann", robot, start, t, None, None, result, asked, time.time()))
                t += 0.2
            engine.reset()
            rec.on_reset(DialogueReset(time.time()))
        rec.close()
    return sorted(p for p in root.iterdir() if p.is_dir())


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory, bundles: tuple[Path, Path]) -> tuple[Path, Path]:
    """Two recording folders (2 + 1 sessions) answered by bundle A, their human turns labelled
    (one turn skipped, one left unlabelled)."""
    first = tmp_path_factory.mktemp("rec1")
    second = tmp_path_factory.mktemp("rec2")
    sessions = record(first, bundles[0], DIALOGUES[:2]) + record(second, bundles[0], DIALOGUES[2:])
    assert len(sessions) == 3
    k = 0
    for session in sessions:
        turns = [json.loads(line) for line in (session / "turns.jsonl").read_text().splitlines()]
        for turn in turns:
            if turn["from_robot"]:
                continue
            k += 1
            if k == 2:
                continue  # left unlabelled
            label = SKIP if k == 4 else LABELS[k % len(LABELS)]
            append_label(session, TurnLabel(turn["id"], label, "tester", time.time()), LABELS)
    return first, second


def _expected_f1(report, bundle_index: int):
    """f1_report over (label, replayed emotion) of the labelled turns, computed here."""
    from ugotme.server.labels import read_labels

    gold, pred = [], []
    for s in report.replays[bundle_index]:
        labels = read_labels(Path(s.path))
        for t in s.turns:
            lab = labels.get(t.id)
            if not t.from_robot and lab is not None and lab.label != SKIP:
                gold.append(LABELS.index(lab.label))
                pred.append(LABELS.index(t.replay_emotion))
    return f1_report(gold, pred)


def test_every_session_through_every_bundle_scored_on_its_labels(recordings, bundles) -> None:
    report = run_report(ReportOptions(recordings, bundles))
    a, b = report.bundles
    assert [f.name for f in report.bundles] == ["A", "B"]
    assert a.version.endswith("@0.0.1-stub") and b.version.endswith("@0.0.2-stub")
    human = sum(not robot for d in DIALOGUES for _, robot in d)
    assert a.sessions == b.sessions == 3 and a.human_turns == b.human_turns == human
    assert report.labels.labelled == human - 2 and report.labels.skipped == 1 and report.labels.unknown == 0
    for k, f in enumerate(report.bundles):
        assert f.labelled == human - 2 and f.errors == 0
        expected = _expected_f1(report, k)
        assert f.f1 == expected  # the metric code `ugotme eval` uses, over the labelled turns only
        assert int(np.sum(f.confusion)) == f.labelled
        assert f.latency_ms_p50 is not None and f.latency_ms_p95 >= f.latency_ms_p50
    # A answered the sessions live: its replay agrees with the recording; the recorded row scores the same
    assert a.agreement_with_recorded == 1.0 and a.compared_with_recorded == human
    assert report.recorded.f1 == a.f1
    turns_a = [t.replay_emotion for s in report.replays[0] for t in s.turns if not t.from_robot]
    turns_b = [t.replay_emotion for s in report.replays[1] for t in s.turns if not t.from_robot]
    (pair,) = report.pairs
    assert pair.turns == human and pair.agreement == pytest.approx(np.mean([x == y for x, y in zip(turns_a, turns_b)]))
    assert b.agreement_with_recorded == pytest.approx(pair.agreement)
    assert report.failures == [] and report.retries == 0 and report.runner == "in-process"


def test_sessions_left_out_say_why(recordings, bundles, tmp_path) -> None:
    root = tmp_path / "rec"
    shutil.copytree(recordings[0], root)
    good, pruned = sorted(p for p in root.iterdir())
    assert main(["record-prune", str(pruned), "--keep-turns-only"]) == 0
    corrupt = root / "zz-corrupt"
    shutil.copytree(good, corrupt)
    (corrupt / "session.json").write_text("{not json")
    empty = root / "zz-empty"
    empty.mkdir()
    (empty / "turns.jsonl").write_text("")
    report = run_report(ReportOptions((root,), bundles[:1]))
    codes = {Path(f.path).name: f.problem for f in report.failures}
    assert codes == {pruned.name: SessionProblem.FRAMES_PRUNED, corrupt.name: SessionProblem.CORRUPT,
                     empty.name: SessionProblem.NO_TURNS}
    assert all(f.failed for f in report.failures) and report.sessions_found == 4 and report.bundles[0].sessions == 1
    doc = report_json(report)
    assert sorted(f["problem"] for f in doc["failures"]) == ["corrupt", "frames_pruned", "no_turns"]


def test_cli_report_json_and_plot(recordings, bundles, tmp_path, capsys) -> None:
    out, png = tmp_path / "report.json", tmp_path / "report.png"
    args = ["replay", str(recordings[0]), str(recordings[1]), "--bundle", str(bundles[0]), "--bundle",
            str(bundles[1]), "--json", str(out)]
    plot = importlib.util.find_spec("matplotlib") is not None  # --plot needs the bench extra
    if plot:
        args += ["--plot", str(png)]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "w-F1" in text and "  A-B  " in text and "agree-rec" in text and "recorded answers (live)" in text
    assert "turn 1:" not in text  # per-turn lines only for one bundle
    doc = json.loads(out.read_text())
    assert [b["name"] for b in doc["report"]["bundles"]] == ["A", "B"]
    assert len(doc["replays"]) == 2 and len(doc["replays"][0]["sessions"]) == 3
    assert not plot or png.stat().st_size > 10_000


def test_one_bundle_keeps_the_per_turn_output(recordings, bundles, capsys) -> None:
    assert main(["replay", str(recordings[1]), "--bundle", str(bundles[0])]) == 0
    text = capsys.readouterr().out
    human = sum(not robot for _, robot in DIALOGUES[2])
    assert text.count(" same ") == human and "CHANGED" not in text and f"summary: human_turns={human}" in text
    assert "w-F1" in text


def test_progress_bar_only_on_a_terminal() -> None:
    from ugotme.server.replay_run import Progress

    assert progress_bar_for(io.StringIO()) is None

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    stream = Tty()
    bar = progress_bar_for(stream)
    assert isinstance(bar, ProgressBar)
    bar(Progress(1, 4, 10, 40, 3.0, 0))
    bar.close()
    line = stream.getvalue()
    assert "1/4 sessions" in line and "10/40 turns" in line and "ETA 0:00:09" in line and line.endswith("\n")


# --- Ray ---------------------------------------------------------------------------------------

@pytest.fixture(scope="session")
def ray_runtime():
    """One local Ray runtime for every Ray test (2 CPUs), shut down at the end."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def _figures(report) -> dict:
    """The report without what timing changes (latency, wall time, where it ran)."""
    doc = report_json(report)
    for key in ("runner", "workers", "retries", "seconds", "ray_start_s", "actors_start_s"):
        doc.pop(key)
    for f in [*doc["bundles"], doc["recorded"]]:
        f.pop("latency_ms_p50"), f.pop("latency_ms_p95")
    for per_bundle in doc["replays"]:
        for s in per_bundle:
            for t in s["turns"]:
                t.pop("replay_ms")
    return doc


def test_ray_answers_equal_the_in_process_run(ray_runtime, recordings, bundles) -> None:
    local = run_report(ReportOptions(recordings, bundles))
    on_ray = run_report(ReportOptions(recordings, bundles, ray="auto", actors=2))
    assert on_ray.workers == 2 and on_ray.retries == 0 and on_ray.runner.startswith("ray auto")
    assert _figures(on_ray) == _figures(local)  # every answer's figures, bit for bit


def test_a_dead_worker_s_session_is_given_again(ray_runtime, recordings, bundles) -> None:
    local = run_report(ReportOptions(recordings, bundles))
    killed: list[int] = []

    def kill_first_worker(progress) -> None:
        if not killed:  # the worker that finished first dies before its next session
            killed.append(progress.worker_pid)
            os.kill(progress.worker_pid, signal.SIGKILL)

    report = run_report(ReportOptions(recordings, bundles, ray="auto", actors=2), kill_first_worker)
    assert killed and killed[0] != os.getpid()
    assert report.retries == 1 and report.failures == []
    assert _figures(report) == _figures(local)
    assert ", 1 retry," in format_report(report)


@pytest.mark.skipif(not (MELD_DIR / "dev_sent_emo.csv").is_file(), reason="MELD csv absent")
def test_eval_on_ray_equals_in_process(ray_runtime, tmp_path) -> None:
    from ugotme.export.training.evaluate import EvalOptions, evaluate_bundle

    bundle = make_stub_bundle(tmp_path / "stub", padding="dynamic", max_tokens=128)
    local = evaluate_bundle(EvalOptions(bundle, MELD_DIR, "dev", limit_dialogues=4))
    on_ray = evaluate_bundle(EvalOptions(bundle, MELD_DIR, "dev", limit_dialogues=4, ray="auto", actors=2))
    assert on_ray.report == local.report
    assert on_ray.predictions == local.predictions
