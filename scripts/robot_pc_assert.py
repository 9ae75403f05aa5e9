"""Checks of scripts/robot_pc_check.sh (standard library only: runs in any of its venvs).

  wheel WHEEL                       the wheel holds the runtime, server, robot client, their data and
                                    the systemd files, and no tests; prints its size
  bounds PYPROJECT LOWEST.txt       each runtime dependency's lowest-direct resolution is its declared
                                    lower bound (so a range is only as wide as what CI ran)
  turns ROBOT.jsonl --human N       `ugotme robot` answered every turn: N human turns with an emotion
                                    and an expression, robot turns as context, no error
  versions                          the runtime dependencies installed here, one line
  locked LOCK                       every distribution installed here is pinned by LOCK at that version
                                    (a dependency added without `bash scripts/lock.sh` fails)
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import logging
import re
import sys
import tomllib
import zipfile
from pathlib import Path

log = logging.getLogger("robot_pc_assert")

RUNTIME_DISTS = ("numpy", "onnxruntime", "opencv-python-headless", "tokenizers", "pyzmq")
LABELS = {"neutral", "surprise", "fear", "sadness", "joy", "disgust", "anger"}
WHEEL_MUST_HOLD = (
    "ugotme/cli.py", "ugotme/runtime/engine.py", "ugotme/runtime/text/prompt.py",
    "ugotme/runtime/text/tokenizer_file.py", "ugotme/runtime/scheduling/scheduler.py",
    "ugotme/server/server.py", "ugotme/server/view/static/index.html", "ugotme/robot_client/cli.py",
    "ugotme/wire/protocol.py", "ugotme/deploy/ugotme.service", "ugotme/deploy/ugotme.env",
)


class CheckFailed(Exception):
    """A robot-PC check that did not hold."""


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _release(version: str) -> tuple[int, ...]:
    m = re.match(r"\d+(\.\d+)*", version)
    if not m:
        raise CheckFailed(f"cannot read version {version!r}")
    return tuple(int(p) for p in m.group(0).split("."))


def check_wheel(wheel: Path) -> str:
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
    missing = [n for n in WHEEL_MUST_HOLD if n not in names]
    if missing:
        raise CheckFailed(f"{wheel.name} lacks {missing}")
    if not any(n.startswith("ugotme/robot_client/assets/") for n in names):
        raise CheckFailed(f"{wheel.name} lacks the robot client's assets")
    strays = sorted(n for n in names if n.startswith(("tests/", "ugotme/tests/")) or n.endswith(".pyc"))
    if strays:
        raise CheckFailed(f"{wheel.name} holds files it should not: {strays[:5]}")
    return f"{wheel.name}: {wheel.stat().st_size / 2**20:.1f} MiB, {len(names)} files"


def lower_bounds(pyproject: Path) -> dict[str, str]:
    deps = tomllib.loads(pyproject.read_text(encoding="utf-8"))["project"]["dependencies"]
    bounds = {}
    for dep in deps:
        m = re.fullmatch(r"\s*([A-Za-z0-9_.-]+)\s*>=\s*([0-9][0-9.]*)\s*", dep.split(";")[0])
        if not m:
            raise CheckFailed(f"runtime dependency {dep!r} has no plain '>=' lower bound")
        bounds[_norm(m.group(1))] = m.group(2)
    return bounds


def pins(lock: Path) -> dict[str, str]:
    out = {}
    for line in lock.read_text(encoding="utf-8").splitlines():
        m = re.match(r"([A-Za-z0-9_.-]+)==(\S+)", line.strip())
        if m:
            out[_norm(m.group(1))] = m.group(2)
    return out


def check_bounds(pyproject: Path, lock: Path) -> str:
    bounds, got = lower_bounds(pyproject), pins(lock)
    wrong = []
    for name, bound in bounds.items():
        if name not in got:
            raise CheckFailed(f"{lock}: {name} not resolved")
        want = _release(bound)
        if _release(got[name])[:len(want)] != want:
            wrong.append(f"{name}>={bound} resolved {got[name]}")
    if wrong:
        raise CheckFailed("declared lower bounds that the lowest install does not reach (raise them to what "
                          "ran): " + "; ".join(wrong))
    return "every declared lower bound installed: " + " ".join(f"{n}=={got[n]}" for n in bounds)


def check_turns(robot_out: Path, human: int) -> str:
    rows = [json.loads(line) for line in robot_out.read_text(encoding="utf-8").splitlines() if line.strip()]
    errors = [r for r in rows if r.get("error")]
    if errors:
        raise CheckFailed(f"turns with errors: {errors}")
    answered = [r for r in rows
                if not (r.get("robot") or r.get("from_robot") or r.get("reset") or r.get("partial"))]
    if len(answered) != human:
        raise CheckFailed(f"{len(answered)} human turns answered, expected {human}: {rows}")
    for r in answered:
        if r.get("emotion") not in LABELS or not r.get("expression"):
            raise CheckFailed(f"turn without an emotion and an expression: {r}")
    trips = ", ".join(f"{r['emotion']} {r['round_trip_ms']:.0f} ms" for r in answered)
    return f"{len(answered)} human turns answered ({trips}), {len(rows) - len(answered)} others"


def installed_versions() -> str:
    parts = []
    for dist in RUNTIME_DISTS:
        try:
            parts.append(f"{dist}=={importlib.metadata.version(dist)}")
        except importlib.metadata.PackageNotFoundError:
            parts.append(f"{dist} MISSING")
    return f"python {sys.version.split()[0]}: " + " ".join(parts)


def check_locked(lock: Path) -> str:
    want = pins(lock)
    unlocked, differ = [], []
    for dist in importlib.metadata.distributions():
        name = _norm(dist.metadata["Name"])
        if name in ("ugotme", "pip", "setuptools", "wheel"):
            continue
        if name not in want:
            unlocked.append(f"{name}=={dist.version}")
        elif want[name] != dist.version:
            differ.append(f"{name} {dist.version} (lock {want[name]})")
    if unlocked or differ:
        raise CheckFailed(f"{lock} is stale (run `bash scripts/lock.sh`): not in it: {unlocked}; other "
                          f"versions: {differ}")
    return f"every installed distribution is pinned by {lock.name}"


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="robot-pc: %(message)s", stream=sys.stderr)
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True)
    sub.add_parser("wheel").add_argument("wheel", type=Path)
    b = sub.add_parser("bounds")
    b.add_argument("pyproject", type=Path)
    b.add_argument("lock", type=Path)
    t = sub.add_parser("turns")
    t.add_argument("robot_out", type=Path)
    t.add_argument("--human", type=int, required=True)
    sub.add_parser("versions")
    sub.add_parser("locked").add_argument("lock", type=Path)
    args = p.parse_args(argv)
    try:
        if args.what == "wheel":
            msg = check_wheel(args.wheel)
        elif args.what == "bounds":
            msg = check_bounds(args.pyproject, args.lock)
        elif args.what == "turns":
            msg = check_turns(args.robot_out, args.human)
        elif args.what == "locked":
            msg = check_locked(args.lock)
        else:
            msg = installed_versions()
    except (CheckFailed, OSError, ValueError, KeyError) as exc:
        log.error("FAILED: %s", exc)
        return 1
    sys.stdout.write(msg + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
