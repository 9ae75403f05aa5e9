"""Errors shared by every part of the package (standard library only, so the wire protocol and the
runtime both subclass them without importing each other)."""

from __future__ import annotations

__all__ = ["UGotMeError", "ProtocolError", "TextInputError"]


class UGotMeError(Exception):
    """Base class of every error this package raises on purpose."""


class ProtocolError(UGotMeError, ValueError):
    """A wire message is malformed (wrong parts, bad JSON, unknown type, oversized)."""


class TextInputError(UGotMeError, ValueError):
    """Text from outside holds a lone surrogate or a refused control character (ugotme/text_check.py)."""
