"""Deploying on the robot PC: the systemd unit and settings file shipped in the package, `ugotme
--version`, and the locks (constraints/). The wheel itself is built, installed and run end to end
by scripts/robot_pc_check.sh (CI, after the test suite)."""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import sys
from importlib.resources import files
from pathlib import Path

import pytest

import ugotme
from ugotme.cli import build_parser, main
from ugotme.wire.security import generate_keys

tomllib = pytest.importorskip("tomllib")  # Python 3.11+

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = files("ugotme") / "deploy"
VENV_IN_UNIT = "/opt/ugotme/venv"


def unit_entries(text: str) -> list[tuple[str, str, str]]:
    """(section, key, value) of a systemd unit file, in order (keys may repeat)."""
    section, out = "", []
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        out.append((section, key.strip(), value.strip()))
    return out


def unit() -> list[tuple[str, str, str]]:
    return unit_entries((DEPLOY / "ugotme.service").read_text(encoding="utf-8"))


def one(entries: list[tuple[str, str, str]], section: str, key: str) -> str:
    values = [v for s, k, v in entries if (s, k) == (section, key)]
    assert len(values) == 1, f"[{section}] {key}: {values}"
    return values[0]


def environment_defaults(entries: list[tuple[str, str, str]]) -> dict[str, str]:
    env = {}
    for s, k, v in entries:
        if (s, k) == ("Service", "Environment"):
            name, _, value = v.partition("=")
            env[name] = value
    return env


def env_file() -> dict[str, str]:
    out = {}
    for raw in (DEPLOY / "ugotme.env").read_text(encoding="utf-8").splitlines():
        line = raw.strip()
        if line and not line.startswith("#"):
            name, sep, value = line.partition("=")
            assert sep and re.fullmatch(r"UGOTME_[A-Z_]+", name), line
            out[name] = value
    return out


def test_version_flag(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"ugotme {ugotme.__version__}"


def test_deploy_files_are_package_data():
    assert (DEPLOY / "ugotme.service").is_file() and (DEPLOY / "ugotme.env").is_file()
    config = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    assert "deploy/*" in config["tool"]["setuptools"]["package-data"]["ugotme"]


def test_unit_restarts_on_failure_logs_to_journald_and_takes_its_paths_as_settings():
    entries = unit()
    assert one(entries, "Service", "Restart") == "on-failure"
    assert one(entries, "Service", "StandardError") == "journal"
    assert one(entries, "Service", "KillSignal") == "SIGTERM"  # the server's clean stop
    assert one(entries, "Service", "EnvironmentFile") == "-/etc/ugotme/ugotme.env"
    assert one(entries, "Install", "WantedBy") == "multi-user.target"
    exec_start = one(entries, "Service", "ExecStart")
    assert exec_start.startswith(f"{VENV_IN_UNIT}/bin/ugotme ")
    for setting in ("${UGOTME_BUNDLE}", "${UGOTME_KEYS}"):
        assert setting in exec_start
    defaults = environment_defaults(entries)
    assert set(env_file()) == set(defaults), "ugotme.env and the unit's Environment= lines differ"


def test_unit_command_is_a_valid_serve_command(tmp_path):
    """ExecStart with the settings filled in as systemd does, parsed by the real command line."""
    entries = unit()
    defaults = environment_defaults(entries)
    assert (defaults["UGOTME_BUNDLE"], defaults["UGOTME_KEYS"]) == ("/var/lib/ugotme/bundle", "/etc/ugotme/keys")
    for name in ("bundle", "rec"):  # the command line checks that these folders exist ...
        (tmp_path / name).mkdir()
    generate_keys(tmp_path / "keys", ["robot"])  # ... and that the keys are there
    env = {**defaults, "UGOTME_BUNDLE": str(tmp_path / "bundle"), "UGOTME_KEYS": str(tmp_path / "keys"),
           "UGOTME_SERVE_ARGS": f"--record {tmp_path / 'rec'} --view 5562"}
    command = one(entries, "Service", "ExecStart")
    command = re.sub(r"\$\{(\w+)\}", lambda m: env[m.group(1)], command)  # ${X}: one word
    words = []
    for word in shlex.split(command):
        if re.fullmatch(r"\$\w+", word):  # $X: split on white space
            words.extend(env[word[1:]].split())
        else:
            words.append(word)
    args = build_parser().parse_args(words[1:])
    assert args.command == "serve" and args.func.__name__ == "_serve"
    assert Path(args.bundle) == tmp_path / "bundle" and Path(args.curve_dir) == tmp_path / "keys"
    assert args.host == "0.0.0.0" and (args.frame_port, args.turn_port) == (5560, 5561)
    assert Path(args.record) == tmp_path / "rec" and args.view == 5562
    assert args.log_level == "INFO"


def test_systemd_accepts_the_unit(tmp_path):
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed")
    ugotme_bin = Path(sys.executable).parent / "ugotme"
    if not ugotme_bin.is_file():
        pytest.skip(f"{ugotme_bin} missing")
    text = (DEPLOY / "ugotme.service").read_text(encoding="utf-8")
    path = tmp_path / "ugotme.service"
    path.write_text(text.replace(f"{VENV_IN_UNIT}/bin/ugotme", str(ugotme_bin)), encoding="utf-8")
    proc = subprocess.run([analyze, "verify", str(path)], capture_output=True, text=True, timeout=60)
    complaints = [line for line in (proc.stdout + proc.stderr).splitlines()
                  if "ugotme.service" in line or "ignoring" in line.lower()]
    assert proc.returncode == 0 and not complaints, proc.stdout + proc.stderr


def lock_pins(name: str) -> dict[str, str]:
    text = (ROOT / "constraints" / name).read_text(encoding="utf-8")
    assert "bash scripts/lock.sh" in text.splitlines()[1], "locks are written by scripts/lock.sh"
    return {m.group(1).lower(): m.group(2) for m in re.finditer(r"^([A-Za-z0-9_.-]+)==(\S+)", text, re.M)}


def release(version: str) -> tuple[int, ...]:
    return tuple(int(p) for p in re.match(r"\d+(?:\.\d+)*", version).group(0).split("."))


def test_robot_lock_pins_the_runtime_alone_within_the_declared_ranges():
    pins = lock_pins("robot.txt")
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]["dependencies"]
    for dep in deps:
        name, bound = re.fullmatch(r"([A-Za-z0-9_.-]+)>=([0-9.]+)", dep.replace(" ", "")).groups()
        assert name in pins, f"{name} is not in constraints/robot.txt: run bash scripts/lock.sh"
        assert release(pins[name]) >= release(bound), (name, pins[name], bound)
    assert not {"torch", "onnx", "transformers"} & set(pins)


def test_dev_lock_never_pins_torch_or_cuda_and_setup_uses_it():
    pins = lock_pins("dev.txt")
    assert not [p for p in pins if p == "torch" or p.startswith(("nvidia-", "triton"))]
    assert {"transformers", "onnx", "pytest", "tokenizers"} <= set(pins)
    setup = (ROOT / "scripts" / "setup.sh").read_text(encoding="utf-8")
    assert "LOCK=constraints/dev.txt" in setup
    assert setup.count('-c "$LOCK"') == 2  # torch's install and the package's
