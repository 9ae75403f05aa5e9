"""The server beside the robot: the native protocol and the HumanoidVLE-compatible mode (wire
formats in ``ugotme.wire``), its observers and the live operator view (``server/view/``), and
`ugotme serve` / `keys`. Torch-free."""

from ugotme.wire.protocol import PROTOCOL_VERSION

from .server import Server, ServerOptions, run_until_signal

__all__ = ["PROTOCOL_VERSION", "Server", "ServerOptions", "run_until_signal"]
