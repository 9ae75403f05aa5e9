"""`ugotme bench --quick` on a small bundle writes a complete JSON report and a PNG (no timing
asserts: only that every expected row is there and its summary is consistent)."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
pytest.importorskip("onnx")  # the stub bundle is written with onnx

from stubs.make_stub_bundle import make_stub_bundle
from ugotme.bench.report import Row, format_table, latency_row, set_ratio
from ugotme.bench.stats import TimingPlan, summarise, time_calls
from ugotme.bench.targets import evaluate
from vision_scenes import MTCNN_ROLES, mtcnn_dir  # noqa: F401 (fixture)

STAGE_ROWS = ("jpeg_decode 640x480", "jpeg_decode 1280x720", "mtcnn 640x480 ours fp32",
              "mtcnn 1280x720 ours fp32", "mtcnn 1280x720 ours engine setting",
              "face_encoder b1 fp32 per face", "face_encoder b8 fp32 per face",
              "vision worker per frame, whole frames (1 thread)", "vision worker per frame, focus (1 thread)",
              "text_encoder 64 tok fp32",
              "tokenize prompt", "fusion fp32", "policy")
STREAM_ROWS = ("streaming only: frames decoded per s", "streaming only: server CPU",
               "streaming + turns: frames decoded per s", "streaming + turns: server CPU", "server peak RSS")


def test_summary_percentiles_and_ratio():
    lat = summarise([5.0, 1.0, 3.0, 2.0, 4.0])
    assert (lat.min, lat.median, lat.max, lat.runs) == (1.0, 3.0, 5.0, 5)
    assert lat.median <= lat.p95 <= lat.p99 <= lat.max
    with pytest.raises(ValueError):
        summarise([])
    ours, torch_row = latency_row("a", "stage", [2.0, 2.0]), latency_row("b", "stage", [10.0, 10.0])
    set_ratio(ours, torch_row)
    assert ours.ratio == pytest.approx(5.0) and ours.ratio_of == "b"
    assert "5.00x" in format_table([ours, torch_row])


def test_time_calls_follows_the_plan():
    calls = []
    samples = time_calls(lambda: calls.append(1), TimingPlan(warmup=2, runs=7, min_runs=3, max_seconds=60))
    assert len(samples) == 7 and len(calls) == 9 and all(s >= 0 for s in samples)


def test_targets_are_evaluated_not_asserted():
    e2e = latency_row("turn end -> command, streaming 1280x720@25", "e2e", [100.0, 120.0, 300.0], "paper")
    e2e.ratio = 25.0
    rss = Row("server peak RSS", "memory", "paper", unit="MB", value=1600.0)
    meta = {"bundles": {"paper": {"name": "ugotme-paper-size"}}}
    got = {t["target"]: t["met"] for t in evaluate([e2e, rss], meta)}
    assert got == {"turn end -> command p50": True, "turn end -> command p95": False,
                   "end to end vs PyTorch baseline": True, "server peak RSS": False}


@pytest.fixture(scope="module")
def face_stub(tmp_path_factory, mtcnn_dir):
    files = {role: mtcnn_dir / f"{role}.onnx" for role in MTCNN_ROLES}
    return make_stub_bundle(tmp_path_factory.mktemp("bench-stub"), mtcnn_files=files)


@pytest.fixture(scope="module")
def quick_run(face_stub, tmp_path_factory):
    """One `ugotme bench --quick` run with every part, partial turns and a recorded stream (the
    tests below read its printed table, JSON report and PNG)."""
    import contextlib
    import io

    from ugotme.cli import main

    tmp = tmp_path_factory.mktemp("bench-run")
    out, png, printed = tmp / "bench.json", tmp / "bench.png", io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = main(["bench", "--bundle", str(face_stub), "--quick", "--turn-seconds", "1", "--turns", "2",
                     "--partial-match", "0.5", "--partial-lead", "0.2", "--record", "turns",
                     "--engine-option", "speculate_hold=always", "--json", str(out), "--plot", str(png)])
    return {"code": code, "printed": printed.getvalue(), "json": out, "png": png}


@pytest.mark.slow
def test_quick_bench_writes_json_and_plot(quick_run):
    assert quick_run["code"] == 0
    printed = quick_run["printed"]
    assert "| bundle | row |" in printed and "| target |" in printed
    from ugotme.runtime.bundle.cpu import this_cpu
    assert f"Measured on {this_cpu().model}" in printed and "int8 kernel" in printed  # where it ran

    data = json.loads(quick_run["json"].read_text(),
                      parse_constant=lambda c: pytest.fail(f"{c} in the JSON report"))
    machine = data["machine"]
    assert machine["cpu_model"] and machine["logical_cores"] >= 1
    assert machine["int8_kernel"] == this_cpu().kernel.value and machine["cpu_isa_flags"] == sorted(this_cpu().flags)
    assert data["versions"]["onnxruntime"] and data["threads"]["stage_sessions_intra_op"] == 2
    assert data["quick"] is True
    (label,) = data["bundles"]
    assert data["bundles"][label]["baseline"].startswith("unavailable")  # a stub has no torch twin
    rows = {r["name"]: r for r in data["rows"] if r["bundle"] == label}  # the unrecorded run's rows
    missing = [n for n in STAGE_ROWS + STREAM_ROWS if n not in rows]
    assert not missing, missing
    e2e = [r for n, r in rows.items() if n.startswith("turn end -> command")]
    assert e2e[0]["runs"] == 2 and "partial" not in e2e[0]["name"]  # the cold turns come first
    partial_rows = [r for r in e2e[1:] if "last partial" in r["name"]]
    assert len(e2e) in (2, 3) and len(partial_rows) == len(e2e) - 1
    assert sum(r["runs"] for r in partial_rows) == 2  # matched + differed turns
    assert rows["turn path, no frames streaming (worker idle): turn end -> command"]["runs"] == 2
    # the quiet turns' prompts again, in the stream (like against like)
    assert rows["  the same prompts in the stream, server part: text_encoder"]["runs"] == 2
    # the server ran with the option given, and says so; its runs held the cores
    assert data["server_engine_options"]["speculate_hold"] == "always"
    stream = data["bundles"][label]["stream"]
    assert stream["server_stats_end"]["engine"]["partials_held"] >= 1
    assert "vision worker during turns: frames decoded per s" in rows
    cpu = rows["streaming + turns with partials: server CPU"]
    assert "ugotme-vision" in cpu["notes"] and "ugotme-speculate" in cpu["notes"]
    for r in data["rows"]:
        assert r["bundle"] in (label, f"{label} (record turns)")
        if "median" in r:
            assert r["runs"] >= 1 and len(r["samples_ms"]) == r["runs"]
            assert 0 <= r["min"] <= r["median"] <= r["p95"] <= r["p99"] <= r["max"]
        else:
            assert math.isfinite(r["value"]) and r["value"] >= 0
    assert rows["server peak RSS"]["value"] > 10  # MB: a live server process was measured
    assert rows["streaming only: frames decoded per s"]["value"] > 0
    assert quick_run["png"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_bench_stream_with_record_adds_paired_rows(quick_run):
    data = json.loads(quick_run["json"].read_text())
    (label,) = data["bundles"]
    plain = {r["name"] for r in data["rows"] if r["bundle"] == label}
    recorded = {r["name"]: r for r in data["rows"] if r["bundle"] == f"{label} (record turns)"}
    assert {n for n in STREAM_ROWS} <= plain and {n for n in STREAM_ROWS} <= set(recorded)
    assert not {n for n in STAGE_ROWS} & set(recorded)  # only the stream runs again, recorded
    written = recorded["recording: bytes written (whole run)"]
    assert written["value"] > 0 and written["extra"]["turns_written"] >= 2
    stream = data["bundles"][label]["stream_recorded"]
    assert stream["record_frames"] == "turns" and stream["server_stats_end"]["recording"]["frames_written"] > 0
