"""`ugotme demo` end to end: with the fake engine (fast), with the torch-free stub bundle through the
real Engine, and (slow) with the real default bundle when the ``default_bundle`` fixture exists."""

from __future__ import annotations

import io
import re
from pathlib import Path

import pytest

from fake_engine import FakeEngine
from ugotme.demo import DIALOGUE, DemoOptions, default_bundle_dir, run_demo

HUMAN_TURNS = sum(1 for t in DIALOGUE if not t.robot and not t.reset)


def _check_output(text: str, untrained: bool) -> None:
    assert text.count("human:") == HUMAN_TURNS
    assert len(re.findall(r"-> \w+ \(p=\d\.\d\d\), play Chat_G2_\w+\.project", text)) == HUMAN_TURNS
    assert "new dialogue (reset)" in text and "robot:" in text
    assert re.search(r"round trip p50 \d+ ms, p95 \d+ ms", text)
    assert re.search(r"frames: sent \d+, dropped at the robot \d+, received \d+", text)
    assert ("untrained components" in text) == untrained
    assert "FAILED" not in text


@pytest.mark.timeout(120)
def test_demo_with_the_fake_engine() -> None:
    out = io.StringIO()
    engine = FakeEngine(turn_delay_s=0.02)
    assert run_demo(DemoOptions(width=640, height=360, pace=0.4), out, engine_factory=lambda _: engine) == 0
    _check_output(out.getvalue(), untrained=True)
    assert engine.closed and engine.stats().frames_decoded > 100
    kinds = [c.kind for c in engine.calls]
    assert kinds.count("reset") == 1 and kinds.count("turn") == len(DIALOGUE) - 1


@pytest.mark.timeout(120)
def test_demo_compat_wire_with_the_fake_engine() -> None:
    out = io.StringIO()
    # pace only shortens the gaps: the robot plays each turn after the reply to the one before
    assert run_demo(DemoOptions(compat=True, width=640, height=360, pace=0.2), out,
                    engine_factory=lambda _: FakeEngine()) == 0
    assert out.getvalue().count("-> play Chat Expressions.dir/") == HUMAN_TURNS


def test_default_bundle_folder_is_in_the_cache(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_bundle_dir() == tmp_path / "ugotme" / "default-bundle"


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_demo_with_the_real_default_bundle(request: pytest.FixtureRequest) -> None:
    try:
        bundle = request.getfixturevalue("default_bundle")
    except pytest.FixtureLookupError:
        pytest.skip("no default_bundle fixture in conftest.py yet")
    out = io.StringIO()
    # the README's demo on the real bundle (real MTCNN on the 1280x720 scene, MiniLM, fusion), its
    # dialogue at half speed (turns still at least 0.5 s apart; pace changes nothing else)
    assert run_demo(DemoOptions(bundle=Path(bundle), pace=0.5), out) == 0
    text = out.getvalue()
    _check_output(text, untrained="untrained components" in text)


@pytest.mark.timeout(300)
def test_demo_through_the_real_engine_on_a_stub_bundle(tmp_path: Path) -> None:
    """The real Engine (torch-free) behind the demo, on the stub bundle: every turn answered."""
    pytest.importorskip("onnx")  # only to write the stub bundle
    from stubs.make_stub_bundle import make_stub_bundle

    bundle = make_stub_bundle(tmp_path / "stub")
    out = io.StringIO()
    assert run_demo(DemoOptions(bundle=bundle, width=640, height=360, fps=10, pace=0.25), out) == 0
    _check_output(out.getvalue(), untrained=True)


def test_missing_bundle_is_built_with_the_default_export(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import dataclasses

    import ugotme.export.graphs.bundle_writer as bw
    from stubs.make_stub_bundle import make_stub_bundle
    from ugotme.runtime.bundle.manifest import DEFAULT_WEIGHTS_KEY, Manifest, sha256_file
    from ugotme.demo import ensure_bundle, shipped_default_weights

    weights = shipped_default_weights()
    assert weights is not None and weights.name == "vl2e_default.pt"  # the committed default
    calls = []
    built_from = {"sha": sha256_file(weights)}

    def fake_build(opts: bw.ExportOptions) -> None:  # a stub bundle stamped like the exporter does
        calls.append(opts)
        assert opts.overwrite == (len(calls) > 1)
        make_stub_bundle(Path(opts.out))
        m = Manifest.load(Path(opts.out))
        m = dataclasses.replace(m, exporter_versions={**m.exporter_versions, DEFAULT_WEIGHTS_KEY: built_from["sha"]})
        m.write(Path(opts.out))

    monkeypatch.setattr(bw, "build_bundle", fake_build)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    out = io.StringIO()
    path = ensure_bundle(None, out)
    assert path == tmp_path / "ugotme" / "default-bundle"
    assert len(calls) == 1 and calls[0].default and Path(calls[0].out) == path
    assert "Building the default bundle" in out.getvalue()
    assert ensure_bundle(None, io.StringIO()) == path and len(calls) == 1  # built once, then reused
    # the package now ships other default weights: the cached bundle is stale and rebuilt
    m = Manifest.load(path)
    dataclasses.replace(m, exporter_versions={**m.exporter_versions, DEFAULT_WEIGHTS_KEY: "0" * 64}).write(path)
    out = io.StringIO()
    assert ensure_bundle(None, out) == path and len(calls) == 2
    assert "Rebuilding the cached default bundle" in out.getvalue() and "other default weights" in out.getvalue()
    # a bundle the user names is served as it is
    assert ensure_bundle(path, io.StringIO()) == path and len(calls) == 2
