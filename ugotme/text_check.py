"""Text where it enters: every string taken from outside (a wire header, a turn handed to the
Engine) must be well-formed Unicode without control characters other than TAB, LF and CR.

Refused, never silently removed: a lone surrogate (U+D800-U+DFFF; valid JSON as a ``\\udc80``
escape, but not a character: it cannot be written as UTF-8 and the tokenizer rejects it) and the C0
and C1 control characters U+0000-U+0008, U+000B, U+000C, U+000E-U+001F, U+007F-U+009F. Checked
once at the boundary, so nothing that reached the dialogue context can fail a later turn.
"""

from __future__ import annotations

import re

from ugotme.errors import TextInputError

ALLOWED_CONTROLS = "\t\n\r"
_REFUSED = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\x7f-\x9f\ud800-\udfff]")

__all__ = ["ALLOWED_CONTROLS", "check_text", "is_clean", "scrub"]


def is_clean(text: str) -> bool:
    """True when ``text`` holds no refused character."""
    return _REFUSED.search(text) is None


def check_text(text: str, what: str = "text") -> str:
    """Return ``text`` unchanged, or raise TextInputError naming the first refused character."""
    found = _REFUSED.search(text)
    if found is not None:
        ch = found.group()
        kind = "a lone surrogate" if "\ud800" <= ch <= "\udfff" else "a control character"
        raise TextInputError(f"{what} holds {kind} (U+{ord(ch):04X} at index {found.start()}); "
                             "only well-formed Unicode without control characters other than TAB, "
                             "LF and CR is accepted")
    return text


def scrub(text: str) -> str:
    """Our own diagnostic text (an exception's message put into an error reply) with every refused
    character replaced by U+FFFD, so the reply itself is always valid."""
    return _REFUSED.sub("\ufffd", text)
