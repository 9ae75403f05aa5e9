"""`ugotme review` in a real browser: headless Chromium, driven over the DevTools protocol with
real mouse and key events, labels three human turns of a recorded session (a click on a label
button, the key 3 after j, the key 0), reloads the page and must show the same labels, which
must be on disk in the session's labels.jsonl. The screenshot is kept under the test's tmp folder
(and in $UGOTME_ARTIFACTS when set)."""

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
from recorded_session import FACES, HUMAN, record_session
from test_server import wait_for
from ugotme.server.label_cli import ReviewCommand, run_review
from ugotme.server.labels import read_labels

CHROMIUM = find_chromium()
REQUIRED = bool(os.environ.get("UGOTME_REQUIRE_BROWSER"))
STATE = "JSON.stringify(window.ugotmeView || null)"
CARDS = """JSON.stringify([...document.querySelectorAll('#turns .turn.human')].map(li => ({
  id: Number(li.dataset.turnId), label: li.dataset.label, selected: li.classList.contains('selected'),
  on: [...li.querySelectorAll('.labelbar button.on')].map(b => b.dataset.label),
  buttons: li.querySelectorAll('.labelbar button').length})))"""
GREEN = """(() => { const c = document.getElementById('overlay');
  const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let green = 0;
  for (let i = 0; i < d.length; i += 4) { if (d[i + 3] > 200 && d[i] < 100 && d[i + 1] > 200) green++; }
  return green; })()"""
_KEYS = {"j": 74, "k": 75, "0": 48, "3": 51}


def _press(browser: Chromium, key: str) -> None:
    code = _KEYS[key]
    browser.call("Input.dispatchKeyEvent", type="keyDown", key=key, text=key, windowsVirtualKeyCode=code)
    browser.call("Input.dispatchKeyEvent", type="keyUp", key=key, windowsVirtualKeyCode=code)


def _click(browser: Chromium, selector: str) -> None:
    box = json.loads(browser.evaluate(
        "(() => { const e = document.querySelector(%s); e.scrollIntoView({block: 'center'});"
        " const r = e.getBoundingClientRect(); return JSON.stringify([r.x + r.width / 2, r.y + r.height / 2]); })()"
        % json.dumps(selector)))
    for kind in ("mousePressed", "mouseReleased"):
        browser.call("Input.dispatchMouseEvent", type=kind, x=box[0], y=box[1], button="left", clickCount=1)


@pytest.mark.timeout(120)
@pytest.mark.skipif(CHROMIUM is None and not REQUIRED,
                    reason="chromium is not installed (apt-get install -y chromium; CI installs it)")
def test_review_labels_three_turns_and_they_survive_a_reload(tmp_path: Path) -> None:
    assert CHROMIUM is not None, "UGOTME_REQUIRE_BROWSER is set but no chromium is installed"
    session = record_session(tmp_path / "rec")
    out, stop, rc = io.StringIO(), threading.Event(), []
    server = threading.Thread(target=lambda: rc.append(run_review(ReviewCommand(session, port=0,
                                                                                annotator="tester"), out, stop)),
                              daemon=True)
    server.start()
    browser = None
    try:
        assert wait_for(lambda: "http://127.0.0.1:" in out.getvalue(), timeout=15), out.getvalue()
        url = re.search(r"(http://127\.0\.0\.1:\d+/\S*)", out.getvalue()).group(1)
        browser = Chromium(CHROMIUM, tmp_path / "profile")
        browser.navigate(url)
        ready = "(v => v && v.connected && v.turns === 6 && v.labelling && v.progress.total === %d)(window.ugotmeView)"
        assert browser.wait_for(ready % len(HUMAN), timeout=30), browser.evaluate(STATE)
        assert browser.evaluate("document.getElementById('progress').textContent") == f"0 / {len(HUMAN)} labelled"
        cards = json.loads(browser.evaluate(CARDS))
        assert [c["id"] for c in cards] == HUMAN and all(c["buttons"] == 8 for c in cards)

        _click(browser, '#turns .turn.human[data-turn-id="2"] button[data-label="joy"]')  # 1: a click
        assert browser.wait_for("window.ugotmeView.posts === 1", timeout=10), browser.evaluate(STATE)
        state = json.loads(browser.evaluate(STATE))
        assert state["selected"] == 2 and state["review"]["frame"]["seq"] == FACES[2].seq
        assert browser.wait_for("window.ugotmeView.frames >= 1", timeout=10)
        assert browser.evaluate(GREEN) > 50  # the face turn 2 used is boxed on its recorded frame

        _press(browser, "j")  # select turn 4
        assert browser.wait_for("window.ugotmeView.selected === 4", timeout=5)
        _press(browser, "3")  # 2: a key (the third label: fear); the selection moves on to turn 5
        assert browser.wait_for("window.ugotmeView.posts === 2 && window.ugotmeView.selected === 5", timeout=10)
        _press(browser, "0")  # 3: skip turn 5
        assert browser.wait_for("window.ugotmeView.posts === 3", timeout=10), browser.evaluate(STATE)
        want = {"2": "joy", "4": "fear", "5": "skip"}
        assert json.loads(browser.evaluate(STATE))["labelled"] == want
        assert json.loads(browser.evaluate(STATE))["labelErrors"] == 0

        browser.call("Page.reload", ignoreCache=True)
        assert browser.wait_for(ready % len(HUMAN), timeout=30), browser.evaluate(STATE)
        state = json.loads(browser.evaluate(STATE))
        assert state["labelled"] == want and state["posts"] == 0
        assert state["selected"] == 6 and state["review"]["frame"]["seq"] == 9  # the first turn left to label
        cards = {c["id"]: c for c in json.loads(browser.evaluate(CARDS))}
        assert {i: c["on"] for i, c in cards.items()} == {2: ["joy"], 4: ["fear"], 5: ["skip"], 6: []}
        assert browser.evaluate("document.getElementById('progress').textContent") == \
            f"3 / {len(HUMAN)} labelled (1 skipped)"
        on_disk = read_labels(session)
        assert {k: v.label for k, v in on_disk.items()} == {2: "joy", 4: "fear", 5: "skip"}
        assert {v.annotator for v in on_disk.values()} == {"tester"}
        shot = browser.screenshot(tmp_path / "review.png")
        print(f"review screenshot: {shot}")
        artefacts = os.environ.get("UGOTME_ARTIFACTS")
        if artefacts:
            Path(artefacts).mkdir(parents=True, exist_ok=True)
            shutil.copy(shot, Path(artefacts) / shot.name)
    finally:
        if browser is not None:
            browser.close()
        stop.set()
        server.join(10)
    assert rc == [0], out.getvalue()


@pytest.mark.timeout(120)
@pytest.mark.skipif(CHROMIUM is None and not REQUIRED,
                    reason="chromium is not installed (apt-get install -y chromium; CI installs it)")
def test_the_live_view_labels_a_recorded_turn_and_a_plain_one_says_why_not(tmp_path: Path) -> None:
    assert CHROMIUM is not None, "UGOTME_REQUIRE_BROWSER is set but no chromium is installed"
    from recorded_session import LABELS, TURNS, answer
    from ugotme.server.recorder import RecordOptions, SessionRecorder
    from ugotme.server.view import OperatorView, ViewOptions
    from ugotme.server.view.labelling import RecorderDesk

    rec = SessionRecorder(RecordOptions(tmp_path / "live", frames="none"), {}, {"name": "t"})
    live = OperatorView(ViewOptions(port=0), RecorderDesk(rec, "op", LABELS)).start()
    plain = OperatorView(ViewOptions(port=0)).start()
    browser = None
    try:
        for turn in TURNS[:2]:
            event = answer(*turn)
            for obs in (rec, live, plain):
                obs.on_turn(event)
        assert wait_for(lambda: rec.session_of(2) is not None, timeout=5)
        browser = Chromium(CHROMIUM, tmp_path / "profile")
        browser.navigate(live.url)
        assert browser.wait_for("(v => v && v.turns === 2 && v.labelling)(window.ugotmeView)", timeout=30), \
            browser.evaluate(STATE)
        _click(browser, '#turns .turn.human[data-turn-id="2"] button[data-label="surprise"]')
        assert browser.wait_for("window.ugotmeView.posts === 1", timeout=10), browser.evaluate(STATE)
        assert {k: v.label for k, v in read_labels(rec.session_of(2)).items()} == {2: "surprise"}

        browser.navigate(plain.url)
        assert browser.wait_for("(v => v && v.turns === 2 && v.connected)(window.ugotmeView)", timeout=30)
        state = json.loads(browser.evaluate(STATE))
        assert state["labelling"] is False
        assert browser.evaluate("[...document.querySelectorAll('.labelbar button')].every(b => b.disabled)")
        assert "serve --record" in browser.evaluate("document.getElementById('label-status').textContent")
        assert browser.evaluate("document.getElementById('progress').hidden") is True
    finally:
        if browser is not None:
            browser.close()
        plain.close()
        live.close()
        rec.close()
