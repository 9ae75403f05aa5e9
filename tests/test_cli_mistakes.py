"""The command line as a new user meets it: each ordinary mistake, run as a real `ugotme` process,
ends in one line that names the flag or file, a non-zero exit, no traceback and nothing left
behind; argument mistakes are refused before any model, socket or folder is touched (no bundle
loaded: the runtime's "loaded ..." log lines never appear)."""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
import subprocess
import sys
import textwrap
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Optional

import cv2
import numpy as np
import pytest

pytest.importorskip("onnx")  # the stub bundle is written with onnx

from stubs.make_stub_bundle import make_stub_bundle

pytestmark = pytest.mark.timeout(120)

ARG_SECONDS = 20.0  # generous: the machine is shared; no engine loads in any argument case
ENGINE_MARKERS = ("ugotme.runtime.bundle.loader", "engine ready")  # logged once a bundle starts loading


def ugotme(*args: str, timeout: float = 60.0, stdin: Optional[str] = None, env: Optional[dict] = None,
           code: Optional[str] = None) -> tuple[subprocess.CompletedProcess, float]:
    """Run `python -m ugotme ARGS` (or ``python -c CODE ARGS``); (completed process, seconds)."""
    cmd = [sys.executable, "-c", code] if code else [sys.executable, "-m", "ugotme"]
    start = time.monotonic()
    proc = subprocess.run([*cmd, *args], capture_output=True, text=True, timeout=timeout, input=stdin,
                          env={**os.environ, **(env or {})})
    return proc, time.monotonic() - start


def ugotme_many(cases: list[list[str]]) -> list[tuple[subprocess.CompletedProcess, float]]:
    """`ugotme` once per argument list, three at a time (each mostly waits on imports)."""
    with ThreadPoolExecutor(max_workers=3) as pool:
        return list(pool.map(lambda args: ugotme(*args), cases))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def error_lines(stderr: str) -> list[str]:
    """The lines that report an error: argparse's ``PROG: error: ...`` or a logged ERROR."""
    return [line for line in stderr.splitlines() if ": error: " in line or " ERROR " in line]


def assert_one_clear_line(proc: subprocess.CompletedProcess, *names: str) -> str:
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = error_lines(proc.stderr)
    assert len(lines) == 1, proc.stderr
    for name in names:
        assert name in lines[0], lines[0]
    return lines[0]


def assert_no_engine(proc: subprocess.CompletedProcess) -> None:
    for marker in ENGINE_MARKERS:
        assert marker not in proc.stderr, proc.stderr


@pytest.fixture(scope="module")
def bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_stub_bundle(tmp_path_factory.mktemp("stub") / "bundle")


@pytest.fixture(scope="module")
def clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("clip") / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    assert writer.isOpened()
    for i in range(10):
        writer.write(np.full((48, 64, 3), 20 * i, np.uint8))
    writer.release()
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("files")
    cv2.imwrite(str(d / "grey.png"), np.full((48, 64, 3), 128, np.uint8))
    (d / "empty.jpg").write_bytes(b"")
    (d / "a_file").write_text("not a folder")
    (d / "empty_dir").mkdir()
    (d / "script.jsonl").write_text('# a comment\n{"at": 0.5, "text": "hello"}\n')
    return {p.name: p for p in d.iterdir()}


# --- argument mistakes: argparse's error, exit 2, within seconds, nothing loaded or created ------

def _table_cases(bundle: Path, files: dict[str, Path], tmp: Path) -> list[tuple[list[str], str]]:
    """The argument mistakes the command line refuses before anything is loaded (README,
    "Commands"), run as processes."""
    b = str(bundle)
    port = str(free_port())
    script = str(files["script.jsonl"])
    return [
        (["serve", "--bundle", b, "--frame-port", "70000"], "--frame-port"),
        (["serve", "--bundle", b, "--frame-port", port, "--turn-port", port], "--turn-port"),
        (["serve", "--bundle", b, "--max-message-mb", "-1"], "--max-message-mb"),
        (["serve", "--bundle", b, "--view", "0", "--view-fps", "0"], "--view-fps"),
        (["serve", "--bundle", b, "--host", "0.0.0.0"], "--host"),
        (["robot", "--fps", "0", "--turns", script], "--fps"),
        (["robot", "--quality", "0", "--turns", script], "--quality"),
        (["robot", "--quality", "101", "--turns", script], "--quality"),
        (["robot", "--turns", str(tmp / "missing.jsonl")], "missing.jsonl"),
        (["robot", "--frame-port", "99999", "--turns", script], "--frame-port"),
        (["keys", "--out", str(tmp / "keys"), "--client", "../evil"], "--client"),
        (["replay", str(tmp), "--bundle", b, "--json", "/nonexistent/r.json"], "--json"),
        (["--log-level", "loud", "keys", "--out", str(tmp / "keys")], "--log-level"),
    ]


def _more_cases(bundle: Path, files: dict[str, Path], tmp: Path, clip: Path) -> list[tuple[list[str], str]]:
    """More argument mistakes, run in this process (argparse refuses them before `func` runs)."""
    b = str(bundle)
    port = str(free_port())
    script = str(files["script.jsonl"])
    return [
        (["serve", "--bundle", b, "--turn-port", "0", "--view", port, "--frame-port", port], "--view"),
        (["serve", "--bundle", b, "--max-frame-mb", "0"], "--max-frame-mb"),
        (["serve", "--bundle", b, "--max-frame-pixels", "0"], "--max-frame-pixels"),
        (["serve", "--bundle", b, "--frame-hwm", "0"], "--frame-hwm"),
        (["serve", "--bundle", b, "--view", "0", "--view-host", "0.0.0.0"], "--view-host"),
        (["serve", "--bundle", b, "--compat", "humanoidvle"], "--robot"),
        (["serve", "--bundle", b, "--curve-dir", str(files["empty_dir"])], "--curve-dir"),
        (["serve", "--bundle", b, "--record", str(files["a_file"] / "rec")], "--record"),
        (["serve", "--bundle", b, "--record-max-gb", "-1"], "--record-max-gb"),
        (["serve", "--bundle", str(tmp / "no-bundle")], "--bundle"),
        (["serve", "--bundle", b, "--view", "70000"], "--view"),
        (["robot", "--timeout", "0", "--turns", script], "--timeout"),
        (["robot", "--frame-port", "6000", "--turn-port", "6000", "--turns", script], "--turn-port"),
        (["robot", "--turn-port", "0", "--turns", script], "--turn-port"),
        (["robot", "--fps", "nan", "--turns", script], "--fps"),
        (["robot", "--curve-dir", str(files["empty_dir"]), "--turns", script], "--curve-dir"),
        (["detect", "--bundle", b, "--threads", "0", str(files["grey.png"])], "--threads"),
        (["infer", "--bundle", b, "--video", str(clip), "--turns", str(tmp / "missing.jsonl")], "missing.jsonl"),
        (["infer", "--bundle", b, "--video", str(tmp / "none.avi"), "--turns", script], "none.avi"),
        (["infer", "--bundle", b, "--video", str(clip), "--turns", script, "--jpeg-quality", "101"],
         "--jpeg-quality"),
        (["keys", "--out", str(files["a_file"]), "--client", "ok"], "--out"),
        (["replay", str(tmp), "--bundle", b, "--json", str(files["empty_dir"])], "--json"),
        (["record-prune", str(tmp / "none"), "--keep-turns-only"], "none"),
        (["demo", "--view-hold", "-1"], "--view-hold"),
        (["keys", "--out", str(tmp / "keys"), "--log-level", "loud"], "--log-level"),
    ]


def test_argument_mistakes_are_refused_at_once(bundle: Path, files: dict[str, Path], tmp_path: Path) -> None:
    cases = _table_cases(bundle, files, tmp_path)
    for (args, name), (proc, seconds) in zip(cases, ugotme_many([args for args, _ in cases])):
        assert proc.returncode == 2, (args, proc.stderr)
        line = assert_one_clear_line(proc, name)
        assert re.match(r"ugotme( [a-z-]+)?: error: ", line), line  # argparse's own style
        assert_no_engine(proc)
        assert seconds < ARG_SECONDS, (args, seconds)
        assert sorted(p.name for p in tmp_path.iterdir()) == [], args  # no folder, key or file left


def test_more_argument_mistakes(bundle: Path, files: dict[str, Path], clip: Path, tmp_path: Path,
                                capsys: pytest.CaptureFixture[str]) -> None:
    from ugotme.cli import main

    for args, name in _more_cases(bundle, files, tmp_path, clip):
        with pytest.raises(SystemExit) as exc:
            main(args)
        err = capsys.readouterr().err
        assert exc.value.code == 2, (args, err)
        lines = error_lines(err)
        assert len(lines) == 1 and name in lines[0] and re.match(r"ugotme( [a-z-]+)?: error: ", lines[0]), (args, err)
        assert sorted(p.name for p in tmp_path.iterdir()) == [], args


def test_the_error_says_what_is_allowed(bundle: Path) -> None:
    proc, _ = ugotme("serve", "--bundle", str(bundle), "--frame-port", "70000")
    assert "--frame-port: 70000 is not a port (0-65535)" in proc.stderr
    proc, _ = ugotme("robot", "--quality", "101")
    assert "101 is not a JPEG quality (1-100)" in proc.stderr


# --- version, logging flags anywhere, defaults in help ------------------------------------------

def test_version_and_log_level_anywhere(tmp_path: Path) -> None:
    proc, _ = ugotme("--version")
    assert proc.returncode == 0 and proc.stdout.startswith("ugotme ")
    cases = [["--log-level", "debug", "keys", "--out", str(tmp_path / "a")],
             ["keys", "--out", str(tmp_path / "b"), "--log-level", "Warning"],
             ["-v", "keys", "--out", str(tmp_path / "c")], ["keys", "--out", str(tmp_path / "d"), "-q"]]
    for args, (proc, _) in zip(cases, ugotme_many(cases)):
        assert proc.returncode == 0, (args, proc.stderr)


def test_help_shows_defaults_and_no_internals() -> None:
    from ugotme.cli import build_parser

    parser = build_parser()
    subparsers = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for command, sub in subparsers.choices.items():  # every subcommand, export and bench included
        text = sub.format_help()
        assert "(default: None)" not in text and "(default: False)" not in text, command
        assert "--log-level" in text and "--debug" in text, command
    commands = ["serve", "robot", "infer"]
    helps = {c: proc.stdout for c, (proc, _) in zip(commands, ugotme_many([[c, "--help"] for c in commands]))}
    serve = subprocess.CompletedProcess([], 0, helps["serve"])
    flat = " ".join(serve.stdout.split())
    for shown in ("(default: 5560)", "(default: 5561)", "(default: 5.0)", "(default: turns)", "(default: 4"):
        assert shown in flat, shown
    robot = subprocess.CompletedProcess([], 0, helps["robot"])
    flat = " ".join(robot.stdout.split())
    for shown in ("(default: 25.0)", "(default: 90)", "(default: 10.0)", "/reset", "/robot", "/quit"):
        assert shown in flat, shown
    infer = subprocess.CompletedProcess([], 0, helps["infer"])
    flat = " ".join(infer.stdout.split())
    assert "feed.feed" not in flat and "(default: 640)" in flat and "detect" in flat
    top, _ = ugotme("--help")
    assert "default: INFO" in " ".join(top.stdout.split())


# --- what the world refuses: one line, non-zero, nothing half-written ---------------------------

def test_serve_on_a_taken_port_names_it_before_loading(bundle: Path, tmp_path: Path) -> None:
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        taken = str(holder.getsockname()[1])
        record = tmp_path / "rec"
        proc, seconds = ugotme("serve", "--bundle", str(bundle), "--frame-port", taken, "--turn-port", "0",
                               "--record", str(record))
    assert proc.returncode == 2
    assert_one_clear_line(proc, "--frame-port", taken, "in use")
    assert_no_engine(proc)
    assert not record.exists() and seconds < ARG_SECONDS


def test_serve_losing_the_bind_race_leaves_no_recording(bundle: Path, tmp_path: Path) -> None:
    """The port is free when checked and taken when ZeroMQ binds (another server won the race)."""
    code = textwrap.dedent("""
        import socket, sys
        import ugotme.server.cli as cli
        from ugotme.cli import main
        holder = socket.socket(); holder.bind(("127.0.0.1", 0)); holder.listen()
        port = str(holder.getsockname()[1])
        cli.ports_taken = lambda opts: None  # as if it was taken just after the check
        sys.exit(main(["serve", "--bundle", sys.argv[1], "--frame-port", port, "--turn-port", "0",
                       "--record", sys.argv[2]]))
    """)
    record = tmp_path / "rec"
    proc, _ = ugotme(str(bundle), str(record), code=code)
    assert proc.returncode == 2, proc.stderr
    assert_one_clear_line(proc, "--frame-port", "Address already in use", "free ports")
    assert not record.exists()


def test_robot_without_a_server_says_where_it_looked(files: dict[str, Path]) -> None:
    turn_port, frame_port = free_port(), free_port()
    proc, _ = ugotme("robot", "--turn-port", str(turn_port), "--frame-port", str(frame_port), "--timeout", "1",
                     "--turns", str(files["script.jsonl"]), "--width", "64", "--height", "48")
    assert proc.returncode == 1, proc.stderr
    assert_one_clear_line(proc, f"127.0.0.1:{turn_port}", "--timeout", "--curve-dir")


def test_robot_checks_its_script_before_connecting(tmp_path: Path) -> None:
    script = tmp_path / "turns.jsonl"
    script.write_bytes('\ufeff# greeting\n{"at": 1.0, "text": "hi"}\n{"at": 2.0, "txt": "typo"}\n'.encode())
    proc, seconds = ugotme("robot", "--turn-port", str(free_port()), "--turns", str(script))
    assert proc.returncode == 2
    assert_one_clear_line(proc, f"{script}:3", "txt")
    assert seconds < ARG_SECONDS and "no server answered" not in proc.stderr


def test_detect_skips_an_empty_image_and_processes_the_rest(bundle: Path, files: dict[str, Path]) -> None:
    good = str(files["grey.png"])
    proc, _ = ugotme("detect", "--bundle", str(bundle), good, str(files["empty.jpg"]), good)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert [json.loads(line)["image"] for line in proc.stdout.splitlines()] == [good, good]
    assert any("empty.jpg" in line and "0 bytes" in line for line in proc.stderr.splitlines())


def _closed_stdout(args: list[str]) -> subprocess.CompletedProcess:
    """Run with stdout a pipe whose reader is gone (`... | head -1` after its line)."""
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        return subprocess.run([sys.executable, "-m", "ugotme", *args], stdout=write_end, stderr=subprocess.PIPE,
                              text=True, timeout=60)
    finally:
        os.close(write_end)


def test_a_closed_pipe_ends_quietly(bundle: Path, files: dict[str, Path], clip: Path, tmp_path: Path) -> None:
    detect = _closed_stdout(["detect", "--bundle", str(bundle), str(files["grey.png"]), str(files["grey.png"])])
    turns = tmp_path / "turns.jsonl"
    turns.write_text('{"text": "hello there", "start": 0.1, "end": 0.5}\n')
    infer = _closed_stdout(["infer", "--bundle", str(bundle), "--video", str(clip), "--turns", str(turns)])
    for proc in (detect, infer):
        assert proc.returncode == 141, proc.stderr
        assert "Traceback" not in proc.stderr and "Errno 32" not in proc.stderr and "Broken" not in proc.stderr
        assert error_lines(proc.stderr) == [], proc.stderr


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
def test_a_full_disk_is_one_line(bundle: Path, files: dict[str, Path]) -> None:
    with open("/dev/full", "w") as full:
        proc = subprocess.run([sys.executable, "-m", "ugotme", "detect", "--bundle", str(bundle),
                               str(files["grey.png"])], stdout=full, stderr=subprocess.PIPE, text=True, timeout=60)
    assert proc.returncode == 1
    assert_one_clear_line(proc, "No space left on device")


@pytest.mark.parametrize("content, names", [
    (b'{"text": "hi", "start": 0.1, "end": 0.5}\n{"text": "caf\xe9", "start": 0.1, "end": 0.5}\n',
     (":2", "UTF-8")),
    (b'{"text": "hi", "start": 0.1}\n', (":1", "'end'")),
    (b'# comment\n{"text": "hi", "end": 0.5}\n', (":2", "'start' or 'duration'")),
    (b'{"text": "hi", "at": 0.5, "robot": true, "colour": 1}\n', (":1", "colour")),
    (b'{"text": "hi", "start": 0.1, "end": 0.5}\n{not json\n', (":2", "not JSON")),
])
def test_infer_refuses_a_bad_turns_file_naming_its_line(bundle: Path, clip: Path, tmp_path: Path,
                                                        content: bytes, names: tuple[str, ...]) -> None:
    turns = tmp_path / "turns.jsonl"
    turns.write_bytes(content)
    proc, _ = ugotme("infer", "--bundle", str(bundle), "--video", str(clip), "--turns", str(turns))
    assert proc.returncode == 2 and proc.stdout == ""
    assert_one_clear_line(proc, f"{turns}", *names)
    assert_no_engine(proc)  # the whole file is checked before the bundle loads


def test_infer_reads_a_bom_comments_and_the_robots_key_names(bundle: Path, clip: Path, tmp_path: Path) -> None:
    turns = tmp_path / "turns.jsonl"
    turns.write_bytes("\ufeff# the robot greets, then the person answers\n"
                      '{"text": "Hello!", "at": 0.3, "duration": 0.2, "robot": true}\n'
                      '\n   # indented comment\n'
                      '{"text": "I got the job", "start": 0.4, "end": 0.8}\n'.encode())
    proc, _ = ugotme("infer", "--bundle", str(bundle), "--video", str(clip), "--turns", str(turns))
    assert proc.returncode == 0, proc.stderr
    robot, human = (json.loads(line) for line in proc.stdout.splitlines())
    assert robot["from_robot"] and robot["emotion"] is None
    assert human["emotion"] is not None


def test_keys_never_leave_partial_keys(tmp_path: Path) -> None:
    from ugotme.wire.security import SecurityError, generate_keys

    out = tmp_path / "keys"
    with pytest.raises(SecurityError, match="evil"):
        generate_keys(out, ["robot", "../evil"])
    assert not out.exists()
    first, _ = ugotme("keys", "--out", str(out))
    assert first.returncode == 0
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    again, _ = ugotme("keys", "--out", str(out), "--client", "laptop")
    assert again.returncode == 2
    assert_one_clear_line(again, str(out), "already exist")
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before  # nothing added


def test_an_unexpected_failure_is_one_line_unless_debug(tmp_path: Path) -> None:
    code = textwrap.dedent("""
        import sys
        import ugotme.wire.security as security
        from ugotme.cli import main
        def broken(out, clients):
            raise RuntimeError("disk on fire")
        security.generate_keys = broken
        sys.exit(main(sys.argv[1:]))
    """)
    plain, _ = ugotme("keys", "--out", str(tmp_path / "k"), code=code)
    assert plain.returncode == 1
    assert_one_clear_line(plain, "RuntimeError", "disk on fire", "--debug")
    for debug, env in ((["--debug"], None), ([], {"UGOTME_DEBUG": "1"})):
        shown, _ = ugotme("keys", "--out", str(tmp_path / "k"), *debug, code=code, env=env)
        assert shown.returncode == 1 and "Traceback" in shown.stderr and "disk on fire" in shown.stderr


def test_the_readme_turns_example_reads_the_same_in_infer_and_robot(tmp_path: Path) -> None:
    from ugotme.robot_client.script import load_script
    from ugotme.runtime.cli.infer import read_turns

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    section = readme.split("## Turns files", 1)[1]
    example = section.split("```", 2)[1]
    path = tmp_path / "turns.jsonl"
    path.write_text(example, encoding="utf-8")
    infer = [item for _, item in read_turns(path)]
    robot = load_script(path)
    assert len(infer) == len(robot) == 3
    for item, turn in zip(infer, robot):
        assert turn.at == item["end"] and turn.text == item["text"]
        assert turn.robot == bool(item.get("from_robot", False))
        assert abs(turn.start - (item["start"] if "start" in item else item["end"] - item["duration"])) < 1e-9


def test_the_replay_json_is_whole_or_absent(tmp_path: Path) -> None:
    from ugotme.server.record_cli import write_atomic

    target = tmp_path / "r.json"
    write_atomic(target, '{"a": 1}\n')
    assert target.read_text() == '{"a": 1}\n'
    with pytest.raises(UnicodeEncodeError):  # fails part-way through writing
        write_atomic(target, '{"a": "' + "x" * 100_000 + '\ud800"}\n')
    assert target.read_text() == '{"a": 1}\n' and sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]
