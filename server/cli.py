"""Server subcommands: `ugotme serve`, `ugotme keys`."""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from ugotme.runtime.errors import UGotMeError
from ugotme.runtime.jpeg import DEFAULT_MAX_PIXELS, MAX_SIDE
from ugotme.runtime.ring_buffer import DEFAULT_MAX_FRAME_BYTES
from ugotme.wire import protocol as P

from . import record_cli
from .compat import CLOCKS
from .recorder import DEFAULT_MAX_GB, RecordOptions
from .recording_format import FRAME_MODES
from .server import (COMPAT_CHOICES, COMPAT_FRAME_PORT, COMPAT_TURN_PORT, DEFAULT_FRAME_PORT,
                     DEFAULT_TURN_PORT, Server, ServerOptions, run_until_signal)
from .view import DEFAULT_VIEW_PORT, OperatorView, ViewOptions, view_token

log = logging.getLogger(__name__)


@dataclass
class ServeOptions:
    """What `ugotme serve` runs: the bundle, the sockets, and the engine's frame limits."""

    bundle: Path
    server: ServerOptions = field(default_factory=ServerOptions)
    precision: str = "auto"
    max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES  # one frame's payload (a ring slot)
    max_frame_pixels: int = DEFAULT_MAX_PIXELS  # one frame's size once decoded
    record: Optional[RecordOptions] = None  # --record: sessions written there
    view: Optional[ViewOptions] = None  # the live operator page (None: off)


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    _register_serve(sub)
    _register_keys(sub)
    record_cli.register(sub)


def _register_serve(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    p = sub.add_parser("serve", help="serve a bundle to a robot (native protocol or HumanoidVLE-compatible)",
                       description="Serve emotion recognition beside the robot. Wire format: docs/PROTOCOL.md.")
    p.add_argument("--bundle", type=Path, required=True, help="bundle folder (made by `ugotme export`)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (native mode). Anything but loopback needs --curve-dir or --insecure")
    p.add_argument("--frame-port", type=int, default=DEFAULT_FRAME_PORT, help="PULL port for frames (0: any free)")
    p.add_argument("--turn-port", type=int, default=DEFAULT_TURN_PORT, help="ROUTER port for requests (0: any free)")
    p.add_argument("--compat", choices=COMPAT_CHOICES,
                   help="speak the HumanoidVLE robot scripts' wire instead: connect to the robot's PUB and DEALER")
    p.add_argument("--robot", metavar="HOST", help="the robot's address (compat mode)")
    p.add_argument("--robot-frame-port", type=int, default=COMPAT_FRAME_PORT, help="robot's JPEG PUB port")
    p.add_argument("--robot-turn-port", type=int, default=COMPAT_TURN_PORT, help="robot's DEALER port")
    p.add_argument("--compat-clock", choices=CLOCKS, default="arrival",
                   help="compat turn end: 'arrival' (request receipt on this clock, safe) or 'robot' "
                        "(trust ts_end; only with synchronised clocks)")
    p.add_argument("--curve-dir", type=Path, help="CURVE keys folder from `ugotme keys` (native mode)")
    p.add_argument("--insecure", action="store_true",
                   help="allow a non-loopback bind WITHOUT authentication or encryption (logged)")
    p.add_argument("--precision", choices=("auto", "fp32", "int8"), default="auto",
                   help="auto: int8 where the bundle kept it (passed its accuracy gate), else fp32")
    p.add_argument("--max-message-mb", type=float, default=P.MAX_MESSAGE_BYTES / 2**20,
                   help="largest message accepted (a raw 1280x720 frame is 2.7 MB)")
    p.add_argument("--max-frame-mb", type=float, default=DEFAULT_MAX_FRAME_BYTES / 2**20,
                   help="largest frame payload stored (bad_frame beyond it); the frame ring reserves 640 "
                        "of these, resident only as frames fill them: a raw 1280x720 frame needs 2.7")
    p.add_argument("--max-frame-pixels", type=int, default=DEFAULT_MAX_PIXELS,
                   help=f"largest frame in pixels (each side is at most {MAX_SIDE} too), checked before "
                        "decoding (a JPEG's from its header): bounds the memory one decode takes (x3 bytes)")
    p.add_argument("--frame-hwm", type=int, default=50,
                   help="frames queued at the receiver before the robot's sends are refused (counted)")
    p.add_argument("--record", type=Path, metavar="DIR",
                   help="record each dialogue session (turns, replies, faces used, frames) under DIR; it "
                        "holds faces and speech: folders 0700, files 0600 (README: Session recording)")
    p.add_argument("--record-frames", choices=FRAME_MODES, default="turns",
                   help="frames kept with --record: all, only those inside a turn's window (turns), or none")
    p.add_argument("--record-max-gb", type=float, default=DEFAULT_MAX_GB,
                   help="recording size (this run) at which frames stop being kept; turns are still written")
    add_view_arguments(p, DEFAULT_VIEW_PORT)
    p.add_argument("--view-host", default="127.0.0.1",
                   help="address the view binds. Anything but loopback follows the --host rule (--curve-dir or "
                        "--insecure) and gets a random token in its URL (plain HTTP: keep it on a private network)")
    p.set_defaults(func=_serve)


def add_view_arguments(p: argparse.ArgumentParser, const_port: int) -> None:
    """``--view [PORT]`` and ``--view-fps`` (serve and demo)."""
    default = f"default {const_port}; 0: any free port" if const_port else "default: any free port"
    p.add_argument("--view", nargs="?", type=int, const=const_port, default=None, metavar="PORT",
                   help=f"serve the live operator page (frame, face boxes, dialogue, figures) on PORT "
                        f"({default}) of 127.0.0.1; the URL is printed")
    p.add_argument("--view-fps", type=float, default=ViewOptions.max_fps,
                   help="frames a second pushed to each browser (JPEG as received; more costs bandwidth)")


def serve_options(args: argparse.Namespace) -> ServeOptions:
    if args.compat and not args.robot:
        raise ValueError("--compat humanoidvle needs --robot HOST")
    if args.max_frame_mb <= 0 or args.max_frame_pixels < 1:
        raise ValueError("--max-frame-mb and --max-frame-pixels must be positive")
    if not args.record_max_gb >= 0:
        raise ValueError("--record-max-gb must be >= 0")
    record = (RecordOptions(args.record, frames=args.record_frames, max_bytes=int(args.record_max_gb * 2**30))
              if args.record is not None else None)
    view = None
    if args.view is not None:
        host = args.view_host
        view = ViewOptions(host=host, port=args.view, max_fps=args.view_fps,
                           token=view_token(host, args.curve_dir is not None, args.insecure))
    return ServeOptions(bundle=args.bundle, precision=args.precision, view=view, record=record,
                        max_frame_bytes=int(args.max_frame_mb * 2**20), max_frame_pixels=args.max_frame_pixels,
                        server=ServerOptions(
        host=args.host, frame_port=args.frame_port, turn_port=args.turn_port, compat=args.compat,
        robot_host=args.robot or "127.0.0.1", robot_frame_port=args.robot_frame_port,
        robot_turn_port=args.robot_turn_port, compat_clock=args.compat_clock, curve_dir=args.curve_dir,
        insecure=args.insecure, frame_hwm=args.frame_hwm,
        max_message_bytes=int(args.max_message_mb * 2**20)))


def _serve(args: argparse.Namespace) -> int:
    try:
        opts = serve_options(args)
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    from ugotme.runtime.engine import Engine, EngineOptions

    try:
        engine = Engine.from_bundle(opts.bundle, EngineOptions(precision=opts.precision,
                                                               max_frame_bytes=opts.max_frame_bytes,
                                                               max_frame_pixels=opts.max_frame_pixels))
    except UGotMeError as exc:
        log.error("cannot open bundle %s: %s", opts.bundle, exc)
        return 2
    view: Optional[OperatorView] = None
    observers: list[Any] = []
    try:
        if opts.record is not None:
            observers.append(_recorder(opts, engine))
        view = OperatorView(opts.view).start() if opts.view is not None else None
        if view is not None:
            observers.append(view)
        server = Server(engine, opts.server, observers=observers)
        if view is not None:
            view.attach(stats=server.snapshot, info=server.info)
        server.start()
    except (UGotMeError, OSError) as exc:
        log.error("cannot start the server: %s", exc)
        for obs in observers:  # a server that never started does not close them
            obs.close()
        engine.close()
        return 2
    if view is not None:
        sys.stdout.write(f"operator view: {view.url}\n")
        sys.stdout.flush()
    try:
        return run_until_signal(server)
    finally:
        engine.close()


def _recorder(opts: ServeOptions, engine: Any) -> Any:
    """The SessionRecorder for ``opts.record``."""
    from .recorder import recorder_for

    if opts.record is None:
        raise ValueError("no --record folder")
    return recorder_for(engine, opts.bundle, opts.record, opts.server)


def _register_keys(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    p = sub.add_parser("keys", help="generate CurveZMQ key pairs for the server and its robots",
                       description="Writes DIR/server.key(_secret), DIR/clients/NAME.key (allowed public "
                                   "keys) and DIR/client_secrets/NAME.key_secret (copy to each robot).")
    p.add_argument("--out", type=Path, required=True, help="new folder for the keys")
    p.add_argument("--client", action="append", default=None,
                   help="client name (repeatable; default: robot)")
    p.set_defaults(func=_keys)


def _keys(args: argparse.Namespace) -> int:
    from ugotme.wire.security import SecurityError, generate_keys

    try:
        written = generate_keys(args.out, args.client or ["robot"])
    except SecurityError as exc:
        log.error("%s", exc)
        return 2
    for path in written:
        sys.stdout.write(f"{path}\n")
    return 0


__all__ = ["register", "ServeOptions", "serve_options", "add_view_arguments"]
