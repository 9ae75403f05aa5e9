"""Typed errors raised at the runtime's boundaries (each names what was wrong)."""

from __future__ import annotations

from ugotme.errors import ProtocolError, TextInputError, UGotMeError

__all__ = ["UGotMeError", "ManifestError", "FrameDecodeError", "TextInputError", "TurnError", "ProtocolError"]


class ManifestError(UGotMeError, ValueError):
    """A bundle's manifest is malformed, or the bundle's files or graphs do not match it."""


class FrameDecodeError(UGotMeError, ValueError):
    """Frame bytes could not be decoded (corrupt or truncated JPEG, wrong raw size, bad format)."""


class TurnError(UGotMeError, ValueError):
    """A dialogue turn is invalid (empty or oversized text, bad timestamps)."""
