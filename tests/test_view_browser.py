"""The operator view in a real browser: `ugotme demo --view` (run_demo) serves the real Engine on a
stub bundle with the real MTCNN graphs, streams the demo scene and plays its dialogue; headless
Chromium, driven over the DevTools protocol, must show the frame, the face boxes (the active
speaker marked) and each turn's seven bars. The screenshot is kept as a test artefact: under the
test's tmp folder, and copied into $UGOTME_ARTIFACTS when that is set (CI)."""

from __future__ import annotations

import io
import json
import os
import re
import shutil
import threading
from pathlib import Path

import pytest

from cdp_browser import Chromium, find_chromium
from test_server import wait_for
from vision_scenes import MTCNN_ROLES, mtcnn_dir  # noqa: F401 (fixture)

CHROMIUM = find_chromium()
# CI (.ci/run) installs chromium and sets this: there a missing browser is a failure, not a skip.
REQUIRED = bool(os.environ.get("UGOTME_REQUIRE_BROWSER"))

STATE = "JSON.stringify(window.ugotmeView || null)"
TURN_CARDS = """JSON.stringify([...document.querySelectorAll('#turns .turn')].map(li => ({
  text: li.querySelector('.text').textContent, robot: li.classList.contains('robot'),
  bars: [...li.querySelectorAll('.bar')].map(b => ({label: b.dataset.label, p: Number(b.dataset.p),
    width: b.getBoundingClientRect().width, track: b.parentElement.getBoundingClientRect().width})),
  chosen: (li.querySelector('.label.chosen') || {}).textContent || null})))"""
# Pixels of the overlay drawn in the active speaker's colour (#3ddc84) and the other faces' (#ffd54a).
OVERLAY = """(() => { const c = document.getElementById('overlay');
  const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let green = 0, yellow = 0;
  for (let i = 0; i < d.length; i += 4) { if (d[i + 3] < 200) continue;
    if (d[i] < 100 && d[i + 1] > 200 && d[i + 2] > 100 && d[i + 2] < 170) green++;
    if (d[i] > 230 && d[i + 1] > 190 && d[i + 2] < 120) yellow++; }
  const img = document.getElementById('frame');
  return JSON.stringify({green, yellow, w: c.width, h: c.height, img: [img.naturalWidth, img.naturalHeight]}); })()"""


@pytest.mark.slow
@pytest.mark.timeout(420)
@pytest.mark.skipif(CHROMIUM is None and not REQUIRED,
                    reason="chromium is not installed (apt-get install -y chromium; CI installs it)")
def test_operator_view_in_headless_chromium(tmp_path: Path, mtcnn_dir) -> None:
    assert CHROMIUM is not None, "UGOTME_REQUIRE_BROWSER is set but no chromium is installed"
    pytest.importorskip("onnx")  # only to write the stub bundle
    from stubs.make_stub_bundle import make_stub_bundle
    from ugotme.demo import DIALOGUE, DemoOptions, run_demo

    bundle = make_stub_bundle(tmp_path / "bundle", mtcnn_files={r: mtcnn_dir / f"{r}.onnx" for r in MTCNN_ROLES})
    spoken = [t for t in DIALOGUE if not t.reset]
    out, stop, rc = io.StringIO(), threading.Event(), []
    opts = DemoOptions(bundle=bundle, width=640, height=360, fps=10, pace=0.5, view=0, view_hold_s=240)
    demo = threading.Thread(target=lambda: rc.append(run_demo(opts, out, stop=stop)), daemon=True)
    demo.start()
    browser = None
    try:
        assert wait_for(lambda: "Operator view: http://127.0.0.1:" in out.getvalue(), timeout=60), out.getvalue()
        url = re.search(r"Operator view: (http://\S+)", out.getvalue()).group(1)
        browser = Chromium(CHROMIUM, tmp_path / "profile")
        browser.navigate(url)
        done = ("(v => v && v.turns === %d && v.resets === 1 && v.frames >= 3 && v.boxes >= 1 && v.active"
                " && v.figures >= 1)(window.ugotmeView)" % len(spoken))
        ok = browser.wait_for(done, timeout=180)
        state = json.loads(browser.evaluate(STATE))
        assert ok, f"page state: {state}; demo output:\n{out.getvalue()}"
        cards = json.loads(browser.evaluate(TURN_CARDS))[::-1]  # the page lists the newest first
        assert [c["text"] for c in cards] == [t.text for t in spoken]
        for card, turn in zip(cards, spoken):
            if turn.robot:
                assert card["robot"] and card["bars"] == []
                continue
            bars = card["bars"]
            assert [b["label"] for b in bars] == state["labels"] and len(bars) == 7
            assert abs(sum(b["p"] for b in bars) - 1.0) < 1e-3
            for b in bars:  # each bar is drawn at its probability's share of the track
                assert abs(b["width"] - b["p"] * b["track"]) <= 1.5, b
            assert card["chosen"] == max(bars, key=lambda b: b["p"])["label"]
        overlay = json.loads(browser.evaluate(OVERLAY))
        assert overlay["img"] == [640, 360] and (overlay["w"], overlay["h"]) == (640, 360)
        assert overlay["green"] > 100, overlay  # the active speaker's box is on the canvas
        assert state["untrained"], "the untrained-components warning is shown for the stub bundle"
        assert browser.evaluate("document.getElementById('untrained').hidden") is False
        shot = browser.screenshot(tmp_path / "operator-view.png")
        assert shot.stat().st_size > 10_000
        print(f"operator view screenshot: {shot}")
        artefacts = os.environ.get("UGOTME_ARTIFACTS")
        if artefacts:
            Path(artefacts).mkdir(parents=True, exist_ok=True)
            print(f"copied to {shutil.copy(shot, Path(artefacts) / shot.name)}")
    finally:
        if browser is not None:
            browser.close()
        stop.set()
        demo.join(60)
    assert rc == [0], out.getvalue()
