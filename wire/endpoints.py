"""TCP endpoints for ZeroMQ sockets, as both ends bind and connect them."""

from __future__ import annotations

import zmq

__all__ = ["tcp_address", "tcp_endpoint", "bind_tcp"]


def tcp_address(host: str) -> str:
    """``tcp://host`` (an IPv6 address in brackets)."""
    return f"tcp://[{host}]" if ":" in host and not host.startswith("[") else f"tcp://{host}"


def tcp_endpoint(host: str, port: int) -> str:
    """``tcp://host:port``."""
    return f"{tcp_address(host)}:{port}"


def bind_tcp(sock: zmq.Socket, host: str, port: int) -> int:
    """Bind ``sock`` on host:port (0: a free port, pyzmq's bind_to_random_port) and return the port."""
    if port == 0:
        return sock.bind_to_random_port(tcp_address(host))
    sock.bind(tcp_endpoint(host, port))
    return port
