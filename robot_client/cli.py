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

from ugotme import cli_args
from ugotme.cli_args import UsageError
from ugotme.errors import UGotMeError
from ugotme.wire import protocol as P
from ugotme.wire.security import ClientCurve

from .compat_robot import CompatRobot, CompatRobotOptions
from .executor import LoggingExecutor
from .link import LinkOptions, NativeLink, RequestTimeout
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
    p.add_argument("--frame-port", type=cli_args.port, help="frames port (default: native 5560, compat 5000)")
    p.add_argument("--turn-port", type=cli_args.port, help="turns port (default: native 5561, compat 2021)")
    p.add_argument("--compat-robot", action="store_true",
                   help="speak the HumanoidVLE wire as the robot: bind a JPEG PUB and a DEALER")
    p.add_argument("--bind", default="127.0.0.1", help="address to bind in --compat-robot mode")
    p.add_argument("--source", default="scene",
                   help="scene | camera:INDEX | video:PATH | folder:PATH (looped)")
    p.add_argument("--fps", type=cli_args.positive_float, default=25.0, help="frames per second to send")
    p.add_argument("--quality", type=cli_args.quality, default=90,
                   help="JPEG quality 1-100: lower is smaller and faster but blurs faces")
    p.add_argument("--width", type=cli_args.positive_int, help="requested camera/scene width")
    p.add_argument("--height", type=cli_args.positive_int, help="requested camera/scene height")
    p.add_argument("--turns", type=cli_args.file_or_stdin, default="-", metavar="FILE",
                   help="turns file (JSON lines; README: Turns files) or - for stdin: a line per utterance; "
                        "'/partial TEXT' an ASR interim transcript, '/robot TEXT' the robot's own sentence "
                        "(context only), '/reset' a new dialogue, '/quit' (or end of input) stops")
    p.add_argument("--curve-dir", type=cli_args.existing_dir,
                   help="keys folder from `ugotme keys` (native protocol; needed when the server has keys)")
    p.add_argument("--client-name", default="robot", help="this robot's key name in --curve-dir")
    p.add_argument("--timeout", type=cli_args.positive_float, default=10.0, help="seconds to wait for each answer")
    p.add_argument("--no-utterance-hints", dest="utterance_hints", action="store_false",
                   help="do not send utterance_start at each human turn's start (native protocol)")
    p.set_defaults(func=_run)
    cli_args.add_check(p, _check_args)


def _check_args(args: argparse.Namespace) -> None:
    """What `ugotme robot`'s arguments alone show to be wrong (UsageError naming the flag)."""
    cli_args.distinct_ports([("--frame-port", args.frame_port), ("--turn-port", args.turn_port)])
    for flag, value in (("--frame-port", args.frame_port), ("--turn-port", args.turn_port)):
        if value == 0:
            raise UsageError(flag, "0 is not a port the robot can use; give the server's (or its own) port")
    if args.curve_dir is not None and not args.compat_robot:
        from ugotme.wire.security import SecurityError

        try:
            ClientCurve.from_dir(args.curve_dir, args.client_name)
        except SecurityError as exc:
            raise UsageError("--curve-dir", str(exc)) from None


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
    script: Optional[list[ScriptTurn]] = None
    if opts.turns != "-":
        try:
            script = load_script(Path(opts.turns))  # the whole file checked before any socket opens
        except (ScriptError, OSError) as exc:
            log.error("%s", exc)
            return 2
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
            try:
                info = link.describe()
            except RequestTimeout:
                log.error("no server answered at %s:%d (--server, --turn-port) within %g s (--timeout): is "
                          "`ugotme serve` running there? A server with CURVE keys answers only robots "
                          "given --curve-dir", opts.server, opts.turn_port, opts.timeout_s)
                return 1
            log.info("server %s, bundle %s, mode %s", info.server, info.bundle_version, info.mode)
            if info.untrained_components:
                log.warning("the server's bundle has untrained components: %s (the server's log says whether "
                            "they answer; each reply's used_faces says whether faces went into it)",
                            ", ".join(info.untrained_components))
        turns: Iterable[ScriptTurn]
        if script is None:
            turns = stdin_turns(sys.stdin, time.time(), time.time)
        else:
            turns = script
        client = RobotClient(link, source, StreamOptions(fps=opts.fps, quality=opts.quality),  # type: ignore[arg-type]
                             LoggingExecutor(), timeout_s=opts.timeout_s,
                             utterance_hints=opts.utterance_hints)
        report = client.run(turns, on_outcome=lambda o: (sys.stdout.write(outcome_json(o) + "\n"),
                                                          sys.stdout.flush()))
    except BrokenPipeError:
        raise  # the command line ends quietly (`| head`)
    except (UGotMeError, ScriptError, OSError, ValueError) as exc:
        log.error("%s", exc)
        return 1
    except KeyboardInterrupt:
        return 130
    finally:
        link.close()  # type: ignore[attr-defined]
    log.info("frames sent %d, dropped %d; corrupt replies %d", report.frames_sent, report.frames_dropped,
             report.replies_corrupt)
    return 1 if any(o.error for o in report.outcomes) else 0
