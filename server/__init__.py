"""The server beside the robot: the native protocol (docs/PROTOCOL.md), the HumanoidVLE-compatible
mode, transport security, and `ugotme serve` / `keys` / `demo`. Torch-free."""

from ugotme.wire.protocol import PROTOCOL_VERSION
from .server import Server, ServerOptions, run_until_signal

__all__ = ["PROTOCOL_VERSION", "Server", "ServerOptions", "run_until_signal"]
