"""Who may open the operator view: its options and the bind rule it shares with the ZMQ sockets."""

from __future__ import annotations

import hmac
import logging
import secrets
from dataclasses import dataclass
from typing import Optional

from ugotme.wire.security import check_bind, is_loopback

log = logging.getLogger(__name__)

__all__ = ["ViewOptions", "view_token", "token_ok", "DEFAULT_VIEW_PORT"]

DEFAULT_VIEW_PORT = 5562  # beside the native frame (5560) and turn (5561) ports


@dataclass
class ViewOptions:
    """Where the view listens and how much it keeps for its browsers.

    token: when set, every request must carry ``?token=...`` (403 otherwise); required off loopback.
    max_fps: frames pushed to each browser per second at most (the JPEG as received, base64 in SSE).
    max_clients: browsers connected at once; one more gets 503.
    queue_events: per-browser queue of turn/figure events; when full the oldest is dropped (counted).
    history_turns: turns (and resets) replayed to a browser that connects late.
    send_timeout_s: a browser that accepts no bytes for this long is disconnected (counted).
    keepalive_s: an SSE comment is sent when nothing else was, so proxies and browsers keep the stream.
    figures_every_s: how often the live figures are computed and pushed.
    """

    host: str = "127.0.0.1"
    port: int = DEFAULT_VIEW_PORT  # 0: any free port (see OperatorView.port)
    token: Optional[str] = None
    max_fps: float = 5.0
    max_clients: int = 4
    queue_events: int = 256
    history_turns: int = 100
    send_timeout_s: float = 5.0
    keepalive_s: float = 15.0
    figures_every_s: float = 1.0

    def __post_init__(self) -> None:
        if self.max_fps <= 0 or self.max_clients < 1 or self.queue_events < 1 or self.history_turns < 0:
            raise ValueError("view options: max_fps > 0, max_clients >= 1, queue_events >= 1, history_turns >= 0")
        if self.token is not None and not self.token:
            raise ValueError("view token must not be empty")
        if not is_loopback(self.host) and self.token is None:
            raise ValueError(f"a view bound to {self.host} (not loopback) needs a token")


def view_token(host: str, curve: bool, insecure: bool) -> Optional[str]:
    """The token a view on ``host`` needs: None on loopback; off loopback the ZMQ sockets' rule
    applies first (``curve``: CURVE keys were given, or ``insecure``; else SecurityError), then a
    fresh random token."""
    if is_loopback(host):
        return None
    if not curve:
        check_bind(host, None, insecure)
    log.warning("the operator view on %s is plain HTTP: the token in its URL is its only protection; "
                "keep it on a private network", host)
    return secrets.token_urlsafe(18)


def token_ok(expected: Optional[str], given: Optional[str]) -> bool:
    """True when no token is needed, or ``given`` equals it (compared in constant time)."""
    if expected is None:
        return True
    return given is not None and hmac.compare_digest(expected.encode(), given.encode())
