"""Read a ``tokenizer.json`` with whichever ``tokenizers`` release is installed, unpadded and untruncated.

``tokenizers`` changed its Python API in 1.0: a ``Tokenizer`` is now an editable description whose
``padding`` and ``truncation`` are settable properties (``None``: off) and which encodes only once
``compile()`` has turned it into a ``CompiledTokenizer``; ``no_padding()`` and ``no_truncation()``
are gone, and so are ``encode``/``decode`` on the ``Tokenizer`` itself. Releases 0.15 to 0.23 encode
with the ``Tokenizer`` directly. Both give the same ids for the same file (tests/test_text.py runs
on both: the full set-up has 0.2x, the robot-PC install 1.x). The rest of the runtime sees only
:class:`TokenizerFile`'s four methods.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Iterable, Optional, Sequence

import tokenizers

log = logging.getLogger(__name__)

__all__ = ["TokenizerFile", "TokenizerFileError", "tokenizers_api"]


class TokenizerFileError(ValueError):
    """A tokenizer file that could not be read (missing, not JSON, not a tokenizer)."""


def tokenizers_api() -> int:
    """The installed ``tokenizers`` API generation: 1 (``compile()``, from 1.0) or 0 (0.15-0.23)."""
    return 1 if hasattr(tokenizers.Tokenizer, "compile") else 0


def _unpadded_encoder(tk: Any) -> Any:
    """The object that encodes for ``tk`` with padding and truncation switched off."""
    if hasattr(tk, "compile"):  # tokenizers >= 1.0
        tk.padding = None
        tk.truncation = None
        return tk.compile()
    tk.no_padding()
    tk.no_truncation()
    return tk


class TokenizerFile:
    """A tokenizer that never pads or truncates (whatever its file says): the prompt layout does both."""

    def __init__(self, tk: Any) -> None:
        """``tk``: a ``tokenizers.Tokenizer`` of either API (it is reconfigured, not copied)."""
        self._enc = _unpadded_encoder(tk)

    @classmethod
    def load(cls, path: Path) -> "TokenizerFile":
        """Read ``path``; every failure is a :class:`TokenizerFileError` naming the file."""
        path = Path(path)
        if not path.is_file():
            raise TokenizerFileError(f"tokenizer file {path} is missing")
        try:
            return cls(tokenizers.Tokenizer.from_file(str(path)))
        except Exception as exc:  # 0.x raises plain Exception from Rust; 1.x ValueError, OSError
            raise TokenizerFileError(f"tokenizer file {path} could not be read: {exc}") from exc

    def encode(self, text: str) -> list[int]:
        """Token ids of ``text`` with the post-processor's special tokens."""
        return list(self._enc.encode(text).ids)

    def encode_batch(self, texts: Sequence[str]) -> list[list[int]]:
        return [list(e.ids) for e in self._enc.encode_batch(list(texts))]

    def token_to_id(self, token: str) -> Optional[int]:
        return self._enc.token_to_id(token)

    def decode(self, ids: Iterable[int], skip_special_tokens: bool = True) -> str:
        """Text of ``ids`` (special tokens left out by default, as in both ``tokenizers`` APIs)."""
        return self._enc.decode([int(i) for i in ids], skip_special_tokens=skip_special_tokens)
