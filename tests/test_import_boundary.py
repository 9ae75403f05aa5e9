"""The torch-free boundary: importing the runtime, server and robot client and running an Engine
turn on a stub bundle loads none of torch, onnx, transformers or ray (checked in a fresh interpreter)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

pytest.importorskip("onnx")  # only to write the stub bundle, in this (parent) process

from stubs.make_stub_bundle import make_stub_bundle

FORBIDDEN = ("torch", "onnx", "transformers", "ray")
PACKAGES = ("ugotme.runtime", "ugotme.server", "ugotme.robot_client", "ugotme.wire")

CHILD = textwrap.dedent("""
    import importlib, json, pkgutil, sys
    bundle = sys.argv[1]
    imported, failed = [], {}
    for pkg in %(packages)r:
        mod = importlib.import_module(pkg)
        imported.append(pkg)
        for info in pkgutil.walk_packages(mod.__path__, pkg + "."):
            try:
                importlib.import_module(info.name)
                imported.append(info.name)
            except Exception as exc:  # noqa: BLE001 - every failure is reported to the parent
                failed[info.name] = repr(exc)
    from ugotme.runtime.engine import Engine, EngineOptions
    with Engine.from_bundle(bundle, EngineOptions.of(seed=0)) as eng:
        eng.push_frame(bytes([0] * 48), 0.0, 0, fmt="bgr8", width=4, height=4)
        eng.wait_idle()
        r = eng.on_turn("hello there", 0.0, 1.0)
    forbidden = sorted(m for m in sys.modules if m.split(".")[0] in %(forbidden)r)
    print(json.dumps({"imported": imported, "failed": failed, "forbidden": forbidden,
                      "emotion": r.emotion}))
""") % {"packages": PACKAGES, "forbidden": FORBIDDEN}


def test_runtime_server_client_stay_torch_free(tmp_path):
    bundle = make_stub_bundle(tmp_path / "stub")
    proc = subprocess.run([sys.executable, "-c", CHILD, str(bundle)], capture_output=True, text=True,
                          timeout=120, cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["forbidden"] == [], f"torch-free modules pulled in {report['forbidden']}"
    assert "ugotme.runtime.engine" in report["imported"] and "ugotme.runtime.text.prompt" in report["imported"]
    assert report["emotion"] is not None
    assert report["failed"] == {}, f"modules that failed to import: {report['failed']}"
    assert set(PACKAGES) <= set(report["imported"])


# Who may import whom, in a fresh interpreter: the wire protocol stands below both ends, the robot
# client never loads the server or the runtime, the runtime never loads the server or the wire.
LAYERS = {"ugotme.wire": ("ugotme.runtime", "ugotme.server", "ugotme.robot_client", "ugotme.export"),
          "ugotme.robot_client": ("ugotme.runtime", "ugotme.server", "ugotme.export"),
          "ugotme.runtime": ("ugotme.server", "ugotme.robot_client", "ugotme.wire", "ugotme.export")}

LAYER_CHILD = textwrap.dedent("""
    import importlib, json, pkgutil, sys
    pkg = sys.argv[1]
    mod = importlib.import_module(pkg)
    for info in pkgutil.walk_packages(mod.__path__, pkg + "."):
        importlib.import_module(info.name)
    print(json.dumps(sorted(m for m in sys.modules if m.startswith("ugotme."))))
""")


@pytest.mark.parametrize("package", sorted(LAYERS))
def test_layers_import_only_what_is_below_them(package):
    proc = subprocess.run([sys.executable, "-c", LAYER_CHILD, package], capture_output=True, text=True,
                          timeout=120, cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode == 0, proc.stderr[-3000:]
    loaded = json.loads(proc.stdout.strip().splitlines()[-1])
    above = [m for m in loaded if m.startswith(LAYERS[package])]
    assert above == [], f"{package} loads {above}"
