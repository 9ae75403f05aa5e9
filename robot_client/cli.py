"""`ugotme robot`: stream a camera (or a video, images, the synthetic scene) to a server and play
dialogue turns from a script or stdin; one JSON line per answered turn on stdout."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Optional

from ugotme.errors import UGotMeError
from ugotme.wire import protocol as P
from ugotme.wire.security import ClientCurve

from .compat_robot import CompatRobot, CompatRobotOptions
from .executor import LoggingExecutor
from .link import LinkOptions, NativeLink
from .robot import RobotClient, TurnOutcome
from .script import ScriptError, ScriptTurn, load_script, stdin_turns
from .sources import SourceError, open_source
from .streamer import StreamOptions

log = logging.getLogger(__name__)


@dataclass
class RobotOptions:
    server: str = "127.0.0.1"
    frame_port: int = 5560
    turn_port: int = 5561
    compat_robot: bool = False  # act as a HumanoidVLE robot: bind PUB + DEALER
    bind: str = "127.0.0.1"
    source: str = "scene"
    fps: float = 25.0
    quality: int = 90
    width: Optional[int] = None
    height: Optional[int] = None
    turns: str = "-"  # a script file, or "-" for stdin
    curve_dir: Optional[Path] = None
    client_name: str = "robot"
    timeout_s: float = 10.0
    utterance_hints: bool = True  # native: send utterance_start at each human turn's start


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    p = sub.add_parser("robot", help="the robot side: stream frames, send turns, play expressions",
                       description="Native protocol by default; --compat-robot plays the HumanoidVLE "
                                   "robot scripts' role (binds PUB 5000 and DEALER 2021).")
    p.add_argument("--server", default="127.0.0.1", help="server address (native protocol)")
    p.add_argument("--frame-port", type=int, help="frames port (native default 5560; compat 5000)")
    p.add_argument("--turn-port", type=int, help="turns port (native default 5561; compat 2021)")
    p.add_argument("--compat-robot", action="store_true",
                   help="speak the HumanoidVLE wire as the robot: bind a JPEG PUB and a DEALER")
    p.add_argument("--bind", default="127.0.0.1", help="address to bind in --compat-robot mode")
    p.add_argument("--source", default="scene",
                   help="scene | camera:INDEX | video:PATH | folder:PATH (looped)")
    p.add_argument("--fps", type=float, default=25.0, help="frames per second to send")
    p.add_argument("--quality", type=int, default=90,
                   help="JPEG quality 1-100: lower is smaller and faster but blurs faces")
    p.add_argument("--width", type=int, help="requested camera/scene width")
    p.add_argument("--height", type=int, help="requested camera/scene height")
    p.add_argument("--turns", default="-", help="turn script (JSON lines, see robot_client/script.py) or - for stdin "
                        "(a line per utterance; '/partial TEXT' passes an ASR interim transcript through)")
    p.add_argument("--curve-dir", type=Path, help="keys folder from `ugotme keys` (native protocol)")
    p.add_argument("--client-name", default="robot", help="this robot's key name in --curve-dir")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for each answer")
    p.add_argument("--no-utterance-hints", dest="utterance_hints", action="store_false",
                   help="do not send utterance_start at each human turn's start (native protocol)")
    p.set_defaults(func=_run)


def _options(args: argparse.Namespace) -> RobotOptions:
    compat = bool(args.compat_robot)
    return RobotOptions(
        server=args.server, compat_robot=compat, bind=args.bind, source=args.source, fps=args.fps,
        quality=args.quality, width=args.width, height=args.height, turns=args.turns,
        frame_port=args.frame_port if args.frame_port is not None else (5000 if compat else 5560),
        turn_port=args.turn_port if args.turn_port is not None else (2021 if compat else 5561),
        curve_dir=args.curve_dir, client_name=args.client_name, timeout_s=args.timeout,
        utterance_hints=getattr(args, "utterance_hints", True))


def outcome_json(o: TurnOutcome) -> str:
    """One line describing a turn's outcome."""
    row: dict = {"at": o.turn.at, "text": o.turn.text, "robot": o.turn.robot, "reset": o.turn.reset,
                 **({"partial": True} if o.turn.partial else {}),
                 "round_trip_ms": round(o.round_trip_ms, 2), "error": o.error}
    if isinstance(o.reply, P.TurnReply):
        row.update(emotion=o.reply.emotion, expression=o.reply.expression, used_faces=o.reply.used_faces,
                   untrained_components=o.reply.untrained_components, server_ms=o.reply.timings.get("server_ms"))
    elif o.compat is not None:
        row.update(code=o.compat.code.decode("ascii", "replace"), expression=o.compat.animation)
    return json.dumps(row, ensure_ascii=False)


def _run(args: argparse.Namespace) -> int:
    opts = _options(args)
    try:
        source = open_source(opts.source, width=opts.width, height=opts.height)
    except SourceError as exc:
        log.error("%s", exc)
        return 2
    try:
        if opts.compat_robot:
            link: object = CompatRobot(CompatRobotOptions(host=opts.bind, frame_port=opts.frame_port,
                                                          turn_port=opts.turn_port, timeout_s=opts.timeout_s))
        else:
            curve = ClientCurve.from_dir(opts.curve_dir, opts.client_name) if opts.curve_dir else None
            link = NativeLink(LinkOptions(host=opts.server, frame_port=opts.frame_port,
                                          turn_port=opts.turn_port, curve=curve, timeout_s=opts.timeout_s))
    except (UGotMeError, OSError) as exc:
        source.close()
        log.error("cannot open the robot's sockets: %s", exc)
        return 2
    try:
        if isinstance(link, NativeLink):
            info = link.describe()
            log.info("server %s, bundle %s, mode %s", info.server, info.bundle_version, info.mode)
            if info.untrained_components:
                log.warning("the server's bundle has UNTRAINED components: %s",
                            ", ".join(info.untrained_components))
        turns: Iterable[ScriptTurn]
        if opts.turns == "-":
            turns = stdin_turns(sys.stdin, time.time(), time.time)
        else:
            turns = load_script(Path(opts.turns))
        client = RobotClient(link, source, StreamOptions(fps=opts.fps, quality=opts.quality),  # type: ignore[arg-type]
                             LoggingExecutor(), timeout_s=opts.timeout_s,
                             utterance_hints=opts.utterance_hints)
        report = client.run(turns, on_outcome=lambda o: (sys.stdout.write(outcome_json(o) + "\n"),
                                                          sys.stdout.flush()))
    except (UGotMeError, ScriptError, OSError) as exc:
        log.error("%s", exc)
        return 1
    except KeyboardInterrupt:
        return 130
    finally:
        link.close()  # type: ignore[attr-defined]
    log.info("frames sent %d, dropped %d; corrupt replies %d", report.frames_sent, report.frames_dropped,
             report.replies_corrupt)
    return 1 if any(o.error for o in report.outcomes) else 0
