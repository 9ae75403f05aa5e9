"""Server subcommands: `ugotme serve`, `ugotme keys`."""

from __future__ import annotations

import argparse
import errno
import logging
import shutil
import socket
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import zmq

from ugotme import cli_args
from ugotme.cli_args import UsageError
from ugotme.runtime.errors import UGotMeError
from ugotme.runtime.frames.decode import DEFAULT_MAX_PIXELS, MAX_SIDE
from ugotme.runtime.frames.ring import DEFAULT_MAX_FRAME_BYTES
from ugotme.wire import protocol as P

from . import label_cli, record_cli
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
    label_cli.register(sub)


def _register_serve(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    p = sub.add_parser("serve", help="serve a bundle to a robot (native protocol or HumanoidVLE-compatible)",
                       description="Serve emotion recognition beside the robot. Wire format: docs/PROTOCOL.md.")
    p.add_argument("--bundle", type=cli_args.existing_dir, required=True,
                   help="bundle folder (made by `ugotme export`)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (native mode). Anything but loopback needs --curve-dir or --insecure")
    p.add_argument("--frame-port", type=cli_args.port, default=DEFAULT_FRAME_PORT,
                   help="port the robot streams frames to (0: any free)")
    p.add_argument("--turn-port", type=cli_args.port, default=DEFAULT_TURN_PORT,
                   help="port the robot sends turns and requests to (0: any free)")
    p.add_argument("--compat", choices=COMPAT_CHOICES,
                   help="speak the HumanoidVLE robot scripts' wire instead: connect to the robot's PUB and DEALER")
    p.add_argument("--robot", metavar="HOST", help="the robot's address (compat mode)")
    p.add_argument("--robot-frame-port", type=cli_args.port, default=COMPAT_FRAME_PORT,
                   help="the robot's JPEG PUB port (compat mode)")
    p.add_argument("--robot-turn-port", type=cli_args.port, default=COMPAT_TURN_PORT,
                   help="the robot's DEALER port (compat mode)")
    p.add_argument("--compat-clock", choices=CLOCKS, default="arrival",
                   help="compat turn end: 'arrival' (request receipt on this clock, safe) or 'robot' "
                        "(trust ts_end; only with synchronised clocks)")
    p.add_argument("--curve-dir", type=cli_args.existing_dir,
                   help="CURVE keys folder from `ugotme keys` (native mode)")
    p.add_argument("--insecure", action="store_true",
                   help="allow a non-loopback bind WITHOUT authentication or encryption (logged)")
    p.add_argument("--precision", choices=("auto", "fp32", "int8"), default="auto",
                   help="auto: int8 where the bundle kept it (passed its accuracy gate) and it passes its "
                        "self-check on this CPU (`ugotme check`), else fp32")
    p.add_argument("--max-message-mb", type=cli_args.positive_float, default=P.MAX_MESSAGE_BYTES / 2**20,
                   help="largest message accepted (a raw 1280x720 frame is 2.7 MB)")
    p.add_argument("--max-frame-mb", type=cli_args.positive_float, default=DEFAULT_MAX_FRAME_BYTES / 2**20,
                   help="largest frame payload stored (bad_frame beyond it); the frame ring reserves 640 "
                        "of these, resident only as frames fill them: a raw 1280x720 frame needs 2.7")
    p.add_argument("--max-frame-pixels", type=cli_args.positive_int, default=DEFAULT_MAX_PIXELS,
                   help=f"largest frame in pixels (each side is at most {MAX_SIDE} too), checked before "
                        "decoding (a JPEG's from its header): bounds the memory one decode takes (x3 bytes)")
    p.add_argument("--frame-hwm", type=cli_args.positive_int, default=50,
                   help="frames queued at the receiver before the robot's sends are refused (counted)")
    p.add_argument("--record", type=cli_args.writable_dir, metavar="DIR",
                   help="record each dialogue session (turns, replies, faces used, frames) under DIR; it "
                        "holds faces and speech: folders 0700, files 0600 (README: Session recording)")
    p.add_argument("--record-frames", choices=FRAME_MODES, default="turns",
                   help="frames kept with --record: all, only those inside a turn's window (turns), or none")
    p.add_argument("--record-max-gb", type=cli_args.non_negative_float, default=DEFAULT_MAX_GB,
                   help="recording size (this run) at which frames stop being kept; turns are still written")
    add_view_arguments(p, DEFAULT_VIEW_PORT)
    p.add_argument("--view-host", default="127.0.0.1",
                   help="address the view binds. Anything but loopback follows the --host rule (--curve-dir or "
                        "--insecure) and gets a random token in its URL (plain HTTP: keep it on a private network)")
    p.set_defaults(func=_serve)
    cli_args.add_check(p, check_serve_args)


def check_serve_args(args: argparse.Namespace) -> None:
    """What `ugotme serve`'s arguments alone show to be wrong (raises UsageError naming the flag)."""
    from ugotme.wire.security import SecurityError, ServerCurve, is_loopback

    if args.compat and not args.robot:
        raise UsageError("--robot", "--compat humanoidvle needs the robot's address (--robot HOST)")
    if args.compat:
        cli_args.distinct_ports([("--robot-frame-port", args.robot_frame_port),
                                 ("--robot-turn-port", args.robot_turn_port)])
    else:
        cli_args.distinct_ports([("--frame-port", args.frame_port), ("--turn-port", args.turn_port),
                                 ("--view", args.view)])
    keys = args.curve_dir is not None
    for flag, host, applies in (("--host", args.host, not args.compat), ("--view-host", args.view_host,
                                                                           args.view is not None)):
        if applies and not is_loopback(host) and not keys and not args.insecure:
            raise UsageError(flag, f"refusing to bind {host}: not loopback. Give CURVE keys (--curve-dir, "
                                   "made by `ugotme keys`) or pass --insecure to accept unauthenticated, "
                                   "unencrypted peers")
    if keys and not args.compat:
        try:
            ServerCurve.from_dir(args.curve_dir)
        except SecurityError as exc:
            raise UsageError("--curve-dir", str(exc)) from None


def add_view_arguments(p: argparse.ArgumentParser, const_port: int) -> None:
    """``--view [PORT]`` and ``--view-fps`` (serve and demo)."""
    default = f"default {const_port}; 0: any free port" if const_port else "default: any free port"
    p.add_argument("--view", nargs="?", type=cli_args.port, const=const_port, default=None, metavar="PORT",
                   help=f"serve the live operator page (frame, face boxes, dialogue, figures) on PORT "
                        f"({default}) of 127.0.0.1; the URL is printed")
    p.add_argument("--view-fps", type=cli_args.positive_float, default=ViewOptions.max_fps,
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
    taken = ports_taken(opts)
    if taken:
        log.error("%s", taken)
        return 2
    from ugotme.runtime.engine import Engine, EngineOptions

    try:
        engine = Engine.from_bundle(opts.bundle, EngineOptions.of(precision=opts.precision,
                                                               max_frame_bytes=opts.max_frame_bytes,
                                                               max_frame_pixels=opts.max_frame_pixels))
    except UGotMeError as exc:
        log.error("cannot open bundle %s: %s", opts.bundle, exc)
        return 2
    view: Optional[OperatorView] = None
    observers: list[Any] = []
    record_root_existed = opts.record is not None and Path(opts.record.root).exists()
    try:
        desk = None
        recording = None
        if opts.record is not None:
            recorder = _recorder(opts, engine)
            observers.append(recorder)
            recording = recorder.stats
            desk = _label_desk(recorder, engine)
        view = OperatorView(opts.view, desk).start() if opts.view is not None else None
        if view is not None:
            observers.append(view)
        server = Server(engine, opts.server, observers=observers, recording=recording)
        if view is not None:
            view.attach(stats=server.snapshot, info=server.info)
        server.start()
    except (UGotMeError, OSError, zmq.ZMQError) as exc:
        if isinstance(exc, zmq.ZMQError) and opts.server.compat is None:  # lost the bind race to another server
            log.error("cannot bind %s (--frame-port %d, --turn-port %d): %s%s", opts.server.host,
                      opts.server.frame_port, opts.server.turn_port, exc,
                      "; stop the other server or choose free ports (0: any free)"
                      if exc.errno == zmq.EADDRINUSE else "")
        else:
            log.error("cannot start the server: %s", exc)
        for obs in observers:  # a server that never started does not close them
            obs.close()
        if opts.record is not None and not record_root_existed:  # nothing was served: leave nothing
            shutil.rmtree(opts.record.root, ignore_errors=True)
        engine.close()
        return 2
    if view is not None:
        sys.stdout.write(f"operator view: {view.url}\n")
        sys.stdout.flush()
    try:
        return run_until_signal(server)
    finally:
        engine.close()


def ports_taken(opts: ServeOptions) -> Optional[str]:
    """A line naming the first port this server would bind that something else holds (None: all
    free), found by binding each one briefly before the engine loads. The real bind can still lose
    a race; `_serve` reports that the same way."""
    wanted: list[tuple[str, str, int]] = []
    if opts.server.compat is None:
        wanted += [("--frame-port", opts.server.host, opts.server.frame_port),
                   ("--turn-port", opts.server.host, opts.server.turn_port)]
    if opts.view is not None:
        wanted.append(("--view", opts.view.host, opts.view.port))
    for flag, host, port in wanted:
        if not port:
            continue
        try:
            info = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
            with socket.socket(info[0], socket.SOCK_STREAM) as probe:
                probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as ZeroMQ binds
                probe.bind(info[4])
        except OSError as exc:
            reason = exc.strerror or str(exc)
            return (f"{flag} {port}: cannot bind {host}:{port}: {reason}"
                    + ("; another `ugotme serve` running? Stop it or choose another port (0: any free)"
                       if exc.errno == errno.EADDRINUSE else ""))
    return None


def _recorder(opts: ServeOptions, engine: Any) -> Any:
    """The SessionRecorder for ``opts.record``."""
    from .recorder import recorder_for

    if opts.record is None:
        raise ValueError("no --record folder")
    return recorder_for(engine, opts.bundle, opts.record, opts.server)


def _label_desk(recorder: Any, engine: Any) -> Any:
    """The live view's labels go beside the recording, in each turn's own session folder."""
    from .view.labelling import RecorderDesk, default_annotator

    return RecorderDesk(recorder, default_annotator(), tuple(engine.manifest.labels))


def _register_keys(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    p = sub.add_parser("keys", help="generate CurveZMQ key pairs for the server and its robots",
                       description="Writes DIR/server.key(_secret), DIR/clients/NAME.key (allowed public "
                                   "keys) and DIR/client_secrets/NAME.key_secret (copy to each robot).")
    p.add_argument("--out", type=cli_args.writable_dir, required=True,
                   help="new (or empty) folder for the keys")
    p.add_argument("--client", action="append", default=None, type=_client_name, metavar="NAME",
                   help="a robot's key name: letters, digits, '-', '_', '.' (repeatable; default: robot)")
    p.set_defaults(func=_keys)


def _client_name(text: str) -> str:
    from ugotme.wire.security import SecurityError, check_client_name

    try:
        return check_client_name(text)
    except SecurityError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _keys(args: argparse.Namespace) -> int:
    from ugotme.wire.security import SecurityError, generate_keys

    try:
        written = generate_keys(args.out, args.client or ["robot"])
    except (SecurityError, OSError) as exc:
        log.error("cannot write keys: %s", exc)
        return 2
    for path in written:
        sys.stdout.write(f"{path}\n")
    return 0


__all__ = ["register", "ServeOptions", "serve_options", "add_view_arguments"]
