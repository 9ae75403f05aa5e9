"""Server-Sent Events framing (the WHATWG ``text/event-stream`` format): one event is
``event: NAME``, ``id: N`` and one ``data:`` line of compact JSON, ended by a blank line."""

from __future__ import annotations

import json
import math
from typing import Any

__all__ = ["sse_event", "KEEPALIVE", "RETRY_MS", "retry_line", "jsonable"]

KEEPALIVE = b": keepalive\n\n"  # a comment line: ignored by EventSource, keeps the stream alive
RETRY_MS = 2000  # how long a browser waits before it reconnects a lost stream


def retry_line(ms: int = RETRY_MS) -> bytes:
    return f"retry: {int(ms)}\n\n".encode()


def sse_event(name: str, event_id: int, data: Any) -> bytes:
    """One event as bytes. ``data`` becomes one line of JSON (JSON escapes newlines, so one line
    always holds it); non-finite floats become null, as JSON has no NaN."""
    if not name or any(c in name for c in "\r\n:"):
        raise ValueError(f"bad SSE event name {name!r}")
    body = json.dumps(jsonable(data), separators=(",", ":"), ensure_ascii=False, allow_nan=False)
    return f"event: {name}\nid: {int(event_id)}\ndata: {body}\n\n".encode()


def jsonable(value: Any) -> Any:
    """``value`` with tuples as lists and non-finite floats as None (what JSON can carry)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    return value
