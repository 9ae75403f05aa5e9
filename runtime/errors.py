"""Typed errors raised at the runtime's boundaries (each names what was wrong)."""

from __future__ import annotations


class UGotMeError(Exception):
    """Base class of every error this package raises on purpose."""


class ManifestError(UGotMeError, ValueError):
    """A bundle's manifest is malformed, or the bundle's files or graphs do not match it."""


class FrameDecodeError(UGotMeError, ValueError):
    """Frame bytes could not be decoded (corrupt or truncated JPEG, wrong raw size, bad format)."""


class TextInputError(UGotMeError, ValueError):
    """Text from outside holds a lone surrogate or a refused control character (runtime/text_input.py)."""


class TurnError(UGotMeError, ValueError):
    """A dialogue turn is invalid (empty or oversized text, bad timestamps)."""


class ProtocolError(UGotMeError, ValueError):
    """A wire message is malformed (wrong parts, bad JSON, unknown type, oversized)."""
