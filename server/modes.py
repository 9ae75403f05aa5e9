"""The server's two wire modes, each in one place: how its sockets are secured, opened and named, and
which ``Handler`` serves them (native protocol, or the HumanoidVLE-compatible wire)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Callable, Optional, Protocol

import zmq

from ugotme.wire import protocol as P
from ugotme.wire.endpoints import bind_tcp, tcp_endpoint
from ugotme.wire.security import SecurityError, ServerCurve, check_bind, is_loopback, secure_server_socket

from .compat import CompatHandler
from .engine_api import EngineLike
from .handler import Handler
from .native import NativeHandler
from .stats import ServerStats
from .worker import TurnWorker

log = logging.getLogger(__name__)

__all__ = ["Mode", "Sockets", "MODES", "MODE_NATIVE", "MODE_COMPAT"]

MODE_NATIVE = "native"
MODE_COMPAT = "compat-humanoidvle"


@dataclass(frozen=True)
class Sockets:
    """A mode's two sockets, their ports and where they listen or connect, in words."""

    frames: zmq.Socket
    router: zmq.Socket
    frame_port: int
    turn_port: int
    where: str


class Mode(Protocol):
    """What the Server asks of a wire mode."""

    name: str

    def curve(self, opts: Any) -> Optional[ServerCurve]:
        """The CURVE keys to use (None: plaintext), after refusing what the mode cannot do safely."""

    def open(self, ctx: zmq.Context, opts: Any, curve: Optional[ServerCurve]) -> Sockets:
        """The frame and router sockets, bound or connected."""

    def handler(self, engine: EngineLike, stats: ServerStats, worker: TurnWorker,
                info: Callable[[int], P.Info], opts: Any) -> Handler:
        """The Handler serving the sockets."""


def _sockets(ctx: zmq.Context, frame_type: int, opts: Any) -> tuple[zmq.Socket, zmq.Socket]:
    frames, router = ctx.socket(frame_type), ctx.socket(zmq.ROUTER)
    for sock in (frames, router):
        sock.linger = 0
        # libzmq's hard per-part limit: beyond it the connection is dropped before we see the
        # message. Below it, our own check answers `oversized`.
        sock.setsockopt(zmq.MAXMSGSIZE, P.ZMQ_MAXMSGSIZE_FACTOR * opts.max_message_bytes)
    router.setsockopt(zmq.ROUTER_MANDATORY, 1)  # a reply to a vanished peer is an error, not silence
    return frames, router


class NativeMode:
    """The native protocol: PULL frames and a ROUTER, bound on ``host`` (CURVE off loopback)."""

    name = MODE_NATIVE

    def curve(self, opts: Any) -> Optional[ServerCurve]:
        curve = ServerCurve.from_dir(opts.curve_dir) if opts.curve_dir else None
        check_bind(opts.host, curve, opts.insecure)
        return curve

    def open(self, ctx: zmq.Context, opts: Any, curve: Optional[ServerCurve]) -> Sockets:
        frames, router = _sockets(ctx, zmq.PULL, opts)
        frames.rcvhwm = opts.frame_hwm
        if curve is not None:
            secure_server_socket(frames, curve)
            secure_server_socket(router, curve)
        frame_port = bind_tcp(frames, opts.host, opts.frame_port)
        turn_port = bind_tcp(router, opts.host, opts.turn_port)
        where = f"frames {tcp_endpoint(opts.host, frame_port)}, turns {tcp_endpoint(opts.host, turn_port)}"
        return Sockets(frames, router, frame_port, turn_port, where)

    def handler(self, engine: EngineLike, stats: ServerStats, worker: TurnWorker,
                info: Callable[[int], P.Info], opts: Any) -> Handler:
        return NativeHandler(engine, stats, worker, info, opts.max_message_bytes)


class CompatMode:
    """The HumanoidVLE wire: SUB (conflate) and ROUTER connected to the robot's PUB and DEALER."""

    name = MODE_COMPAT

    def curve(self, opts: Any) -> Optional[ServerCurve]:
        if opts.curve_dir:
            raise SecurityError("CURVE is not available in compat mode: the reference robot scripts "
                                "speak plaintext ZeroMQ")
        if not is_loopback(opts.robot_host):
            log.warning("compat mode: the link to %s is plaintext, as the reference robot scripts are; "
                        "keep it on a private network", opts.robot_host)
        return None

    def open(self, ctx: zmq.Context, opts: Any, curve: Optional[ServerCurve]) -> Sockets:
        frames, router = _sockets(ctx, zmq.SUB, opts)
        frames.setsockopt(zmq.CONFLATE, 1)  # keep only the newest frame if we ever lag
        frames.setsockopt(zmq.SUBSCRIBE, b"")
        frames.connect(tcp_endpoint(opts.robot_host, opts.robot_frame_port))
        router.connect(tcp_endpoint(opts.robot_host, opts.robot_turn_port))
        where = f"robot {opts.robot_host}: frames :{opts.robot_frame_port}, turns :{opts.robot_turn_port}"
        return Sockets(frames, router, opts.robot_frame_port, opts.robot_turn_port, where)

    def handler(self, engine: EngineLike, stats: ServerStats, worker: TurnWorker,
                info: Callable[[int], P.Info], opts: Any) -> Handler:
        return CompatHandler(engine, stats, worker, opts.compat_clock, opts.max_message_bytes)


# ServerOptions.compat -> its mode
MODES: dict[Optional[str], Mode] = {None: NativeMode(), "humanoidvle": CompatMode()}
