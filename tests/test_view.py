"""The operator view without a browser: the SSE stream's bytes over a real socket, the token rule,
the frame rate limit, slow and surplus browsers, closing, and the view behind a real Server."""

from __future__ import annotations

import base64
import threading
import time
from importlib import resources
from pathlib import Path
from typing import Iterator

import cv2
import pytest

from fake_engine import FakeEngine
from sse_client import SSEReader, http_get
from test_server import link_to, push, wait_for
from ugotme.runtime.results import FaceBox
from ugotme.runtime.vision.events import FrameVision
from ugotme.server.observers import DialogueReset, FrameReceived, TurnAnswered
from ugotme.server.server import Server, ServerOptions
from ugotme.server.view import OperatorView, ViewOptions, view_token
from ugotme.server.view.sse import KEEPALIVE, sse_event
from ugotme.wire.security import SecurityError

pytestmark = pytest.mark.timeout(60)
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def jpeg() -> bytes:
    from skimage import data

    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return buf.tobytes()


def _info() -> object:
    class Info:
        server, mode, bundle_version = "ugotme test", "native", "fake-1"
        untrained_components = ["fusion"]
        labels = ["neutral", "surprise", "fear", "sadness", "joy", "disgust", "anger"]
    return Info()


@pytest.fixture()
def view() -> Iterator[OperatorView]:
    v = OperatorView(ViewOptions(port=0, max_fps=20, figures_every_s=0.2))
    v.attach(stats=lambda: {"frames_received": 0}, info=_info)
    v.start()
    yield v
    v.close()


def _frame(seq: int, data: bytes, fmt: str = "jpeg", w: int | None = None, h: int | None = None) -> FrameReceived:
    return FrameReceived(seq, 10.0 + seq * 0.04, fmt, w, h, data, time.time())


def _turn(text: str = "I am so happy today!") -> TurnAnswered:
    result = FakeEngine().on_turn(text, start=1.0, end=2.0)
    return TurnAnswered(text, "Ann", False, 1.0, 2.0, None, None, result, time.time(), time.time())


def test_sse_event_bytes() -> None:
    assert sse_event("turn", 7, {"a": 1, "b": [1.5, float("nan")], "t": ("x", "é\n")}) == (
        'event: turn\nid: 7\ndata: {"a":1,"b":[1.5,null],"t":["x","é\\n"]}\n\n'.encode())
    with pytest.raises(ValueError):
        sse_event("bad\nname", 1, {})


def test_stream_over_a_real_socket(view: OperatorView, jpeg: bytes) -> None:
    reader = SSEReader(view.port)
    try:
        assert reader.status == 200 and reader.headers["content-type"].startswith("text/event-stream")
        assert reader.headers["cache-control"] == "no-store"
        assert reader.next_block() == b"retry: 2000"
        hello = reader.next_event()
        assert hello.name == "hello" and hello.raw.startswith(b"event: hello\nid: ")
        assert hello.data["bundle_version"] == "fake-1" and hello.data["untrained_components"] == ["fusion"]
        assert len(hello.data["labels"]) == 7 and hello.data["max_fps"] == 20
        face = FaceBox((100.0, 80.0, 300.0, 320.0), 0.99, ((0.0, 0.0),) * 5)
        side = FaceBox((420.0, 60.0, 500.0, 160.0), 0.9, ((0.0, 0.0),) * 5)
        view.on_vision(FrameVision(2, 10.08, "OK", 512, 512, (side, face), 1, None))  # a whole-frame pass
        view.on_frame(_frame(3, jpeg))
        view.on_vision(FrameVision(3, 10.12, "OK", 512, 512, (face,), 0, (50.0, 40.0, 400.0, 450.0)))
        turn = _turn()
        view.on_turn(turn)
        view.on_reset(DialogueReset(time.time()))
        got = {}
        while len(got) < 4:
            e = reader.next_event()
            got.setdefault(e.name, e)
        frame, t = got["frame"].data, got["turn"].data
        assert base64.b64decode(frame["jpeg"]) == jpeg and not frame["reencoded"]  # the JPEG as received
        assert frame["seq"] == 3 and frame["vision"]["seq"] == 3 and frame["vision"]["active"] == 0
        assert frame["vision"]["faces"] == [{"box": [100.0, 80.0, 300.0, 320.0], "score": 0.99}]
        assert frame["vision"]["focus"] == [50.0, 40.0, 400.0, 450.0]
        assert frame["whole"]["seq"] == 2 and len(frame["whole"]["faces"]) == 2  # the faces outside the focus
        assert (t["text"], t["speaker"], t["from_robot"]) == ("I am so happy today!", "Ann", False)
        assert t["result"]["emotion"] == "joy" and t["result"]["probabilities"] == turn.result.probabilities
        assert t["result"]["untrained_components"] == ["fusion"] and "total_ms" in t["result"]["timings"]
        assert got["reset"].data["at"] > 0
        figures = got["figures"].data
        assert set(figures["per_s"]) == {"received", "decoded", "strided", "dropped"}
        assert figures["view"]["connected"] == 1 and figures["cpu_cores"] >= 0.0
    finally:
        reader.close()


def test_late_browser_gets_the_dialogue_so_far(view: OperatorView) -> None:
    view.on_turn(_turn("first"))
    view.on_turn(_turn("second"))
    assert wait_for(lambda: view.counts().served == 0 and len(view._history) == 2)
    reader = SSEReader(view.port)
    try:
        texts = [reader.next_event(name="turn").data["text"] for _ in range(2)]
        assert texts == ["first", "second"]
    finally:
        reader.close()


def test_raw_frames_are_shown_as_jpeg(view: OperatorView) -> None:
    import numpy as np

    img = np.zeros((48, 64, 3), np.uint8)
    img[:, :, 2] = 255  # red in RGB order
    reader = SSEReader(view.port)
    try:
        view.on_frame(_frame(1, img.tobytes(), "rgb8", 64, 48))
        frame = reader.next_event(name="frame").data
        decoded = cv2.imdecode(np.frombuffer(base64.b64decode(frame["jpeg"]), np.uint8), cv2.IMREAD_COLOR)
        assert frame["reencoded"] and decoded.shape == (48, 64, 3)
        assert decoded[..., 0].mean() > 200 and decoded[..., 2].mean() < 60  # BGR: blue high once swapped
    finally:
        reader.close()


def test_token_refusal_and_routes() -> None:
    v = OperatorView(ViewOptions(port=0, token="s3cret-token")).start()
    try:
        assert v.url.endswith("/?token=s3cret-token")
        for path in ("/", "/events", "/view.js", "/nothing", "/?token=wrong", "/events?token=s3cret"):
            status, _, _ = http_get(v.port, path)
            assert status == 403, path
        status, headers, body = http_get(v.port, "/?token=s3cret-token")
        assert status == 200 and headers["content-type"].startswith("text/html")
        assert b'src="view.js?token=s3cret-token"' in body and b'href="view.css?token=s3cret-token"' in body
        assert headers["referrer-policy"] == "no-referrer"
        assert "default-src 'self'" in headers["content-security-policy"]
        assert http_get(v.port, "/view.js?token=s3cret-token")[0] == 200
        assert http_get(v.port, "/nothing?token=s3cret-token")[0] == 404
        assert http_get(v.port, "/?token=s3cret-token", method="POST")[0] == 405
        reader = SSEReader(v.port, "/events?token=s3cret-token")
        assert reader.status == 200 and reader.next_event().name == "hello"
        reader.close()
    finally:
        v.close()


def test_view_bind_rule() -> None:
    assert view_token("127.0.0.1", curve=False, insecure=False) is None
    assert view_token("::1", curve=False, insecure=False) is None
    with pytest.raises(SecurityError):
        view_token("0.0.0.0", curve=False, insecure=False)
    token = view_token("0.0.0.0", curve=False, insecure=True)
    assert token and len(token) >= 16 and token != view_token("0.0.0.0", curve=True, insecure=False)
    with pytest.raises(ValueError):
        ViewOptions(host="0.0.0.0")  # off loopback only with a token


def test_serve_view_arguments(tmp_path: Path) -> None:
    from ugotme.cli import build_parser
    from ugotme.server.cli import serve_options

    parse = build_parser().parse_args
    b = str(tmp_path)  # the bundle folder must exist (its contents are judged when it loads)
    assert serve_options(parse(["serve", "--bundle", b])).view is None
    opts = serve_options(parse(["serve", "--bundle", b, "--view"])).view
    assert opts is not None and (opts.host, opts.port, opts.token, opts.max_fps) == ("127.0.0.1", 5562, None, 5.0)
    opts = serve_options(parse(["serve", "--bundle", b, "--view", "0", "--view-fps", "2"])).view
    assert opts is not None and (opts.port, opts.max_fps) == (0, 2.0)
    opts = serve_options(parse(["serve", "--bundle", b, "--view", "--view-host", "0.0.0.0", "--insecure"])).view
    assert opts is not None and opts.token
    with pytest.raises(SystemExit):  # the --host rule, refused by argparse before anything loads
        parse(["serve", "--bundle", b, "--view", "--view-host", "0.0.0.0"])
    demo = build_parser().parse_args(["demo", "--view"])
    assert demo.view == 0 and demo.view_hold == 120.0


def test_frames_are_rate_limited(jpeg: bytes) -> None:
    v = OperatorView(ViewOptions(port=0, max_fps=5)).start()
    stop = threading.Event()

    def feed() -> None:  # 100 frames a second, far above the view's rate
        seq = 0
        while not stop.wait(0.01):
            v.on_frame(_frame(seq, jpeg))
            seq += 1

    feeder = threading.Thread(target=feed, daemon=True)
    reader = SSEReader(v.port)
    try:
        feeder.start()
        reader.next_event(name="frame")
        t0, frames = time.monotonic(), 0
        while time.monotonic() - t0 < 2.0:
            reader.next_event(name="frame")
            frames += 1
        assert 4 <= frames <= 12  # ~5 a second over 2 s (the server's clock ticks, not the feed's)
    finally:
        stop.set()
        feeder.join(5)
        reader.close()
        v.close()


def test_a_slow_browser_is_bounded_and_dropped(jpeg: bytes) -> None:
    v = OperatorView(ViewOptions(port=0, max_fps=50, queue_events=8, send_timeout_s=2.0)).start()
    slow = SSEReader(v.port, rcvbuf=4096)  # never reads after the headers
    fast = SSEReader(v.port)
    try:
        assert wait_for(lambda: v.counts().connected == 2)
        big = jpeg * 2  # a large payload fills the slow socket quickly (the view does not parse it)
        for i in range(200):
            v.on_frame(_frame(i, big))
            v.on_turn(_turn(f"turn {i}"))
            time.sleep(0.005)
        texts = []
        while not texts or texts[-1] != "turn 199":
            texts.append(fast.next_event(name="turn", timeout=20).data["text"])
        assert texts[-1] == "turn 199"
        assert wait_for(lambda: v.counts().dropped_slow == 1, timeout=20)
        counts = v.counts()
        assert counts.connected == 1 and (counts.events_dropped > 0 or counts.frames_replaced > 0)
    finally:
        slow.close()
        fast.close()
        v.close()


def test_too_many_browsers_get_503_and_close_ends_every_stream() -> None:
    v = OperatorView(ViewOptions(port=0, max_clients=1, keepalive_s=0.2)).start()
    first = SSEReader(v.port)
    try:
        assert first.next_event().name == "hello"
        second = SSEReader(v.port)
        assert second.status == 503 and b"too many viewers" in second.body()
        second.close()
        assert first.next_block() == KEEPALIVE.rstrip(b"\n")  # nothing to say: a keepalive comment
        assert v.counts().refused_full == 1
        v.close()
        with pytest.raises(EOFError):
            while True:
                first.next_block(timeout=5)
        assert not [t for t in threading.enumerate() if t.name.startswith("ugotme-view")]
    finally:
        first.close()
        v.close()


def test_the_view_behind_a_real_server(jpeg: bytes) -> None:
    view = OperatorView(ViewOptions(port=0, max_fps=10, figures_every_s=0.3)).start()
    srv = Server(FakeEngine(), ServerOptions(frame_port=0, turn_port=0, poll_ms=20), observers=[view])
    view.attach(stats=srv.snapshot, info=srv.info)
    srv.start()
    link = link_to(srv)
    reader = SSEReader(view.port)
    try:
        assert reader.next_event(name="hello").data["bundle_version"] == "fake-1"
        for i in range(20):
            assert push(link, jpeg, 100.0 + i * 0.04)
        reply = link.turn("I am so happy today!", end=100.7, start=100.2, speaker="Ann")
        turn = reader.next_event(name="turn").data
        assert turn["result"]["emotion"] == reply.emotion == "joy" and turn["speaker"] == "Ann"
        assert reader.next_event(name="frame").data["format"] == "jpeg"
        seen = [reader.next_event(name="figures").data for _ in range(3)]
        assert max(f["totals"]["frames_received"] for f in seen) == 20
        assert seen[-1]["totals"]["turns_served"] == 1 and seen[-1]["turn_latency_ms"]["count"] == 1
    finally:
        reader.close()
        link.close()
        srv.stop()  # closes the view (the server owns its observers)
    assert not [t for t in threading.enumerate() if t.name.startswith("ugotme-view")]


def test_the_page_ships_in_the_package() -> None:
    static = resources.files("ugotme.server.view").joinpath("static")
    for name in ("index.html", "view.js", "view.css"):
        assert static.joinpath(name).is_file(), name
    html = static.joinpath("index.html").read_text()
    assert "view.js{{query}}" in html and "http" not in html.replace("http-equiv", "")  # no CDN, nothing remote
    assert "http" not in static.joinpath("view.js").read_text()
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    setuptools = pyproject["tool"]["setuptools"]
    assert "ugotme.server.view" in setuptools["packages"]
    assert "static/*" in setuptools["package-data"]["ugotme.server.view"]


@pytest.mark.parametrize("compat", [False, True], ids=["native", "compat"])
def test_demo_prints_the_view_url_and_holds_until_stopped(compat: bool) -> None:
    import io
    import re

    from ugotme.demo import DemoOptions, run_demo

    out, stop, rc = io.StringIO(), threading.Event(), []
    opts = DemoOptions(compat=compat, width=640, height=360, pace=0.2, view=0, view_hold_s=60)
    runner = threading.Thread(target=lambda: rc.append(run_demo(opts, out, lambda _: FakeEngine(), stop=stop)))
    runner.start()
    try:
        assert wait_for(lambda: "Operator view: http://127.0.0.1:" in out.getvalue(), timeout=20)
        url = re.search(r"Operator view: (http://\S+)", out.getvalue()).group(1)
        port = int(url.rsplit(":", 1)[1].split("/")[0])
        assert wait_for(lambda: "robot:" in out.getvalue(), timeout=30)
        assert http_get(port, "/")[0] == 200
        reader = SSEReader(port)
        hello = reader.next_event(name="hello").data
        turn = reader.next_event(name="turn", timeout=30).data  # the dialogue so far, or as it comes
        reader.close()
        assert hello["mode"] == ("compat-humanoidvle" if compat else "native") and turn["text"]
        assert "Summary" not in out.getvalue() and not rc  # the dialogue is over or under way: still holding
    finally:
        stop.set()
        runner.join(30)
    assert rc == [0] and "Summary" in out.getvalue()


def test_serve_process_with_view_prints_the_url_and_serves_the_page(tmp_path: Path) -> None:
    """A real `ugotme serve --view 0` process: its printed URL serves the page and the stream;
    SIGINT stops server and view with code 0."""
    import select
    import signal
    import subprocess
    import sys

    pytest.importorskip("onnx")  # only to write the stub bundle
    from stubs.make_stub_bundle import make_stub_bundle

    bundle = make_stub_bundle(tmp_path / "bundle")
    proc = subprocess.Popen([sys.executable, "-m", "ugotme", "serve", "--bundle", str(bundle), "--frame-port", "0",
                             "--turn-port", "0", "--view", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 60)
        assert ready, "no URL printed within 60 s"
        line = proc.stdout.readline()
        assert line.startswith("operator view: http://127.0.0.1:"), line
        port = int(line.rsplit(":", 1)[1].split("/")[0])
        assert http_get(port, "/")[0] == 200
        reader = SSEReader(port)
        hello = reader.next_event(name="hello").data
        reader.close()
        assert hello["bundle_version"] and hello["untrained_components"] and hello["mode"] == "native"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        assert "server stopped" in err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
