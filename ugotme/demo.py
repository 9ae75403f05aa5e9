"""`ugotme demo`: the whole loop on one machine. Builds the default bundle if missing, starts a
server and a robot client on loopback (free ports), streams a scene made from a real face photo
at 25 FPS 1280x720 with a short scripted dialogue, and prints each answer and a latency summary."""

from __future__ import annotations

import importlib.util
import json
import logging
import os
import sys
import threading
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Optional, TextIO

import numpy as np

from ugotme.robot_client.compat_robot import CompatRobot, CompatRobotOptions
from ugotme.robot_client.executor import LoggingExecutor
from ugotme.robot_client.link import LinkOptions, NativeLink
from ugotme.robot_client.robot import RobotClient, RobotReport, TurnOutcome
from ugotme.robot_client.scene import SceneOptions
from ugotme.robot_client.script import ScriptTurn
from ugotme.robot_client.sources import SceneSource
from ugotme.robot_client.streamer import StreamOptions
from ugotme.runtime.errors import UGotMeError
from ugotme.runtime.notes import NoteCode
from ugotme.runtime.bundle.manifest import (DEFAULT_WEIGHTS_KEY, DEFAULT_WEIGHTS_RELPATH, MANIFEST_NAME, Manifest,
                                            sha256_file)
from ugotme.wire import protocol as P
from ugotme.server.answer_source import engine_answer_source
from ugotme.server.engine_api import EngineLike, load_engine
from ugotme.server.server import Server, ServerOptions
from ugotme.server.view import OperatorView, ViewOptions

log = logging.getLogger(__name__)

# Our own lines (not MELD's): robot and human turns, a reset, and emotions of several kinds.
DIALOGUE: tuple[ScriptTurn, ...] = (
    ScriptTurn(at=1.0, text="Hi, I'm Ameca. How has your day been?", robot=True),
    ScriptTurn(at=3.5, text="Honestly? I just got the job I interviewed for!", duration=2.0),
    ScriptTurn(at=5.0, text="That is wonderful news, congratulations!", robot=True),
    ScriptTurn(at=7.5, text="But it means moving away from all my friends.", duration=2.0),
    ScriptTurn(at=9.5, text="Wait, what? They want me to start on Monday?", duration=1.5),
    ScriptTurn(at=10.5, reset=True),
    ScriptTurn(at=11.5, text="Let us start over. What brings you here today?", robot=True),
    ScriptTurn(at=14.0, text="My flight got cancelled and nobody will help me!", duration=2.0),
)


def default_bundle_dir() -> Path:
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "ugotme" / "default-bundle"


@dataclass
class DemoOptions:
    bundle: Optional[Path] = None  # None: the default bundle in the cache folder (built if missing)
    compat: bool = False  # run the HumanoidVLE-compatible wire instead of the native protocol
    fps: float = 25.0
    quality: int = 90
    width: int = 1280
    height: int = 720
    turn_timeout_s: float = 20.0
    pace: float = 1.0  # scales the dialogue's times (tests run it faster)
    view: Optional[int] = None  # serve the operator view on this port (0: any free one); None: off
    view_fps: float = ViewOptions.max_fps
    view_hold_s: float = 120.0  # with the view: keep streaming this long after the dialogue, to look


def shipped_default_weights() -> Optional[Path]:
    """The default weights file the installed package ships (located, not imported: the
    exporter needs torch), or None."""
    spec = importlib.util.find_spec("ugotme.export")
    if spec is None or not spec.submodule_search_locations:
        return None
    path = Path(list(spec.submodule_search_locations)[0]) / DEFAULT_WEIGHTS_RELPATH
    return path if path.is_file() else None


def _stale_reason(path: Path) -> str:
    """Why the cached default bundle at ``path`` no longer matches the shipped default weights
    ("" when it does, or when there is nothing to compare with)."""
    weights = shipped_default_weights()
    if weights is None:
        return ""
    try:
        built_from = Manifest.load(path).exporter_versions.get(DEFAULT_WEIGHTS_KEY, "")
    except UGotMeError as exc:
        return f"its manifest does not load ({exc})"
    if built_from != sha256_file(weights):
        return "it was built from other default weights than this package ships"
    return ""


def ensure_bundle(path: Optional[Path], out: TextIO) -> Path:
    """The bundle folder to serve. ``path`` None: the cached default bundle, built when missing
    and rebuilt when the package's default weights changed since it was built."""
    given = path is not None
    path = Path(path) if given else default_bundle_dir()
    overwrite = False
    if (path / MANIFEST_NAME).is_file():
        reason = "" if given else _stale_reason(path)
        if not reason:
            return path
        out.write(f"Rebuilding the cached default bundle in {path}: {reason} ...\n")
        overwrite = True
    else:
        out.write(f"Building the default bundle in {path} (once; needs the export extra) ...\n")
    out.flush()
    try:
        from ugotme.export.graphs.bundle_writer import ExportOptions, build_bundle  # torch: only when building
    except ImportError as exc:
        raise RuntimeError(f"no bundle at {path} and the exporter is not installed ({exc}); "
                           "install the export extra or pass --bundle DIR") from exc
    build_bundle(ExportOptions(out=path, default=True, overwrite=overwrite))
    return path


def run_demo(opts: DemoOptions, out: TextIO = sys.stdout,
             engine_factory: Optional[Callable[[Path], EngineLike]] = None,
             stop: Optional[threading.Event] = None) -> int:
    """Run the demo; returns 0 when every turn was answered. ``engine_factory`` (tests) replaces
    building the real Engine from the bundle (no bundle is built then unless one is given);
    ``stop`` set ends the view's hold after the dialogue early (Ctrl-C in `ugotme demo --view`)."""
    if engine_factory is None:
        bundle = ensure_bundle(opts.bundle, out)
        engine = load_engine(bundle)
    else:
        engine = engine_factory(opts.bundle or Path("."))
    try:
        return _run(engine, opts, out, stop or threading.Event())
    finally:
        engine.close()


def default_weights_figures() -> str:
    """The shipped default weights' MELD test figures in words ("" when not shipped or not recorded)."""
    weights = shipped_default_weights()
    record = weights.with_suffix(".json") if weights is not None else None
    try:
        evaluation = json.loads(record.read_text(encoding="utf-8"))["evaluation"] if record else {}
        served = evaluation["test_fp32_deployment_prompt"]["weighted_f1"]
        named = evaluation["test_fp32_training_prompt"]["weighted_f1"]
    except (OSError, ValueError, KeyError, TypeError):
        return ""
    return (f"MELD test weighted-F1 {named:.1f} with speaker names in the prompt, {served:.1f} without "
            "(docs/MODEL_CARD.md)")


def untrained_note(engine: EngineLike, default_bundle: bool) -> str:
    """What the untrained components mean for this demo's answers ("" when every one is trained)."""
    source = engine_answer_source(engine)
    if not (source.untrained_used or source.untrained_unused):
        return ""
    names = ", ".join(source.untrained_used + source.untrained_unused)
    if not source.meaningful:
        return (f"untrained components: {names}, used for the answers: the emotions below show the loop "
                "working, not a trained model's judgement")
    figures = default_weights_figures() if default_bundle else ""
    return (f"untrained components: {names}, not used for the answers: they come from "
            f"{'text and faces' if source.faces else 'text alone'}, through the trained text encoder and "
            f"fusion" + (f"; {figures}" if figures else ""))


def _run(engine: EngineLike, opts: DemoOptions, out: TextIO, stop: threading.Event) -> int:
    untrained = untrained_note(engine, default_bundle=opts.bundle is None)
    out.write(f"ugotme demo: bundle {engine.bundle_version}, "
              f"{'HumanoidVLE-compatible' if opts.compat else 'native'} protocol on 127.0.0.1\n")
    if untrained:
        out.write(f"NOTE: {untrained}.\n")
    out.write(f"Streaming a {opts.width}x{opts.height} scene at {opts.fps:g} FPS: one speaker centred, "
              "two distractor faces at the sides.\n\n")
    out.flush()
    source = SceneSource(_scene_options(opts))
    stream = StreamOptions(fps=opts.fps, quality=opts.quality)
    executor = LoggingExecutor()
    view = OperatorView(ViewOptions(port=opts.view, max_fps=opts.view_fps)).start() if opts.view is not None else None
    observers = [view] if view is not None else []
    if opts.compat:
        robot = CompatRobot(CompatRobotOptions(frame_port=0, turn_port=0, timeout_s=opts.turn_timeout_s))
        server = Server(engine, ServerOptions(compat="humanoidvle", robot_frame_port=robot.frame_port,
                                              robot_turn_port=robot.turn_port), observers=observers)
        link: object = robot
    else:
        server = Server(engine, ServerOptions(frame_port=0, turn_port=0), observers=observers)
    if view is not None:
        view.attach(stats=server.snapshot, info=server.info)
    try:
        server.start()
    except BaseException:
        if view is not None:
            view.close()
        raise
    if not opts.compat:
        link = NativeLink(LinkOptions(frame_port=server.frame_port, turn_port=server.turn_port,
                                      timeout_s=opts.turn_timeout_s))
    tail_s = 0.3
    if view is not None:
        tail_s = max(tail_s, opts.view_hold_s)
        out.write(f"Operator view: {view.url}\n  (open it in a browser; after the dialogue the scene goes on "
                  f"streaming for {tail_s:g} s, Ctrl-C ends it)\n\n")
        out.flush()
    try:
        if isinstance(link, NativeLink):
            link.describe(timeout_s=10.0)  # handshake: the server is up
        client = RobotClient(link, source, stream, executor, timeout_s=opts.turn_timeout_s)  # type: ignore[arg-type]
        turns = [replace(t, at=t.at * opts.pace, duration=t.duration * opts.pace) for t in DIALOGUE]
        report = client.run(turns, on_outcome=lambda o: _print_turn(o, out), warmup_s=0.5, tail_s=tail_s,
                            until=stop)
        stats = link.stats(timeout_s=10.0).__dict__ if isinstance(link, NativeLink) else server.snapshot()
    finally:
        server.stop()
        link.close()  # type: ignore[attr-defined]
    _print_summary(report, stats, untrained, out)
    failed = [o for o in report.outcomes if o.error]
    return 1 if failed else 0


def _scene_options(opts: DemoOptions) -> SceneOptions:
    return SceneOptions(width=opts.width, height=opts.height)


def _print_turn(o: TurnOutcome, out: TextIO) -> None:
    t = o.turn
    if o.error:
        out.write(f"[{t.at:5.1f} s] FAILED: {o.error}\n")
    elif t.reset:
        out.write(f"[{t.at:5.1f} s] -- new dialogue (reset) --\n")
    elif t.robot:
        out.write(f"[{t.at:5.1f} s] robot: {t.text!r} (context only, {o.round_trip_ms:.0f} ms)\n")
    elif isinstance(o.reply, P.TurnReply):
        r = o.reply
        p = r.probabilities.get(r.emotion or "", 0.0)
        if r.used_faces:
            faces = f"{r.face_frames} face frames of {r.frames_in_window}"
        else:  # say why: no face found, or faces found but not fused (untrained face encoder)
            codes, code = r.note_codes or [], NoteCode.FACES_NOT_USED.value
            unused = r.notes[codes.index(code)] if code in codes else ""
            faces = f"text only ({unused.split(':')[0]})" if unused else "no face: text only"
        anim = (r.expression or "-").rsplit("/", 1)[-1]
        tm = r.timings
        vision = tm.get("vision_wait_ms", 0.0) + tm.get("vision_tail_ms", 0.0)
        out.write(f"[{t.at:5.1f} s] human: {t.text!r}\n          -> {r.emotion} (p={p:.2f}), play {anim}; "
                  f"{faces}; server {tm.get('server_ms', 0.0):.0f} ms (vision {vision:.0f}, text "
                  f"{tm.get('text_encoder_ms', 0.0):.0f}, fusion {tm.get('fusion_ms', 0.0):.0f}), "
                  f"round trip {o.round_trip_ms:.0f} ms\n")
    else:
        anim = o.compat.animation if o.compat else "?"
        out.write(f"[{t.at:5.1f} s] human: {t.text!r}\n          -> play {anim}; "
                  f"round trip {o.round_trip_ms:.0f} ms\n")
    out.flush()


def _print_summary(report: RobotReport, stats: dict, untrained: str, out: TextIO) -> None:
    human = [o.round_trip_ms for o in report.outcomes if not o.turn.robot and not o.turn.reset and not o.error]
    lat = stats.get("latency_ms", {})
    rt = np.percentile(human, [50, 95]) if human else (0.0, 0.0)
    out.write("\nSummary\n")
    out.write(f"  human turns: {len(human)}; round trip p50 {rt[0]:.0f} ms, p95 {rt[1]:.0f} ms; "
              f"server p50 {lat.get('p50', 0.0):.0f} ms, p95 {lat.get('p95', 0.0):.0f} ms\n")
    engine = stats.get("engine", {})
    out.write(f"  frames: sent {report.frames_sent}, dropped at the robot {report.frames_dropped}, "
              f"received {stats.get('frames_received', 0)}, lost in transit {stats.get('frames_dropped', 0)}, "
              f"decoded {stats.get('frames_decoded', 0)}, strided by the vision worker "
              f"{engine.get('frames_strided', 0)}, decode errors {stats.get('decode_errors', 0)}\n")
    out.write(f"  JPEG encode p50 {report.encode_ms_p50:.1f} ms; {report.seconds:.1f} s in all\n")
    if untrained:
        out.write(f"  {untrained}\n")
    out.flush()
