"""The one contract between the server's threads and a wire mode (native or HumanoidVLE-compatible)."""

from __future__ import annotations

from typing import Any, Optional, Protocol, Sequence

__all__ = ["Handler"]


class Handler(Protocol):
    """A mode's message handling: the frame thread calls ``on_frame``, the router thread the rest."""

    def on_frame(self, parts: Sequence[Any]) -> None:
        """One message from the frame socket: stored in the engine, or counted and dropped."""

    def on_request(self, parts: Sequence[bytes]) -> Optional[list[bytes]]:
        """One router message -> the reply to send now (envelope included), or None when it was
        queued for the turn worker, which sends the reply itself."""

    def failure_reply(self, parts: Sequence[bytes]) -> list[bytes]:
        """The reply to a request whose handling failed outside ``on_request``'s own guard."""
