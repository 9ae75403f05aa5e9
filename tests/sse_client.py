"""A raw-socket Server-Sent Events reader for the operator view's tests (no HTTP library: the
bytes on the wire are what is checked)."""

from __future__ import annotations

import json
import socket
import time
from dataclasses import dataclass
from typing import Any, Optional


@dataclass
class Event:
    name: str
    id: Optional[int]
    data: Any
    raw: bytes


class SSEReader:
    """GET ``path`` on 127.0.0.1:``port``; ``status``/``headers`` from the response, then events."""

    def __init__(self, port: int, path: str = "/events", rcvbuf: Optional[int] = None,
                 timeout: float = 10.0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if rcvbuf is not None:  # before connect, so the window stays small
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.settimeout(timeout)
        self.sock.connect(("127.0.0.1", port))
        self.sock.sendall(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
                          "Accept: text/event-stream\r\n\r\n".encode())
        self._buf = b""
        head = self._until(b"\r\n\r\n", time.monotonic() + timeout)
        lines = head.decode("latin-1").split("\r\n")
        self.status = int(lines[0].split()[1])
        self.headers = {k.strip().lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:] if ln)}

    def _until(self, sep: bytes, deadline: float) -> bytes:
        buf = bytearray(self._buf)
        start = 0
        while (end := buf.find(sep, start)) < 0:
            start = max(0, len(buf) - len(sep) + 1)  # search only what is new
            self.sock.settimeout(max(0.01, deadline - time.monotonic()))
            chunk = self.sock.recv(1 << 20)
            if not chunk:
                self._buf = bytes(buf)
                raise EOFError("stream closed")
            buf += chunk
        self._buf = bytes(buf[end + len(sep):])
        return bytes(buf[:end])

    def body(self, timeout: float = 5.0) -> bytes:
        """The rest of a non-stream response (until the server closes)."""
        deadline = time.monotonic() + timeout
        out = self._buf
        while time.monotonic() < deadline:
            self.sock.settimeout(max(0.01, deadline - time.monotonic()))
            chunk = self.sock.recv(1 << 16)
            if not chunk:
                return out
            out += chunk
        raise TimeoutError("response not finished")

    def next_block(self, timeout: float = 10.0) -> bytes:
        """The next raw block (event, comment or retry), without its blank-line terminator."""
        return self._until(b"\n\n", time.monotonic() + timeout)

    def next_event(self, timeout: float = 10.0, name: Optional[str] = None) -> Event:
        """The next event (of ``name``, when given), skipping comments and retry lines."""
        deadline = time.monotonic() + timeout
        while True:
            raw = self._until(b"\n\n", deadline)
            fields: dict[str, str] = {}
            for line in raw.decode().split("\n"):
                key, _, value = line.partition(": ")
                if key and not line.startswith(":"):
                    fields[key] = value
            if "event" not in fields:
                continue
            event = Event(fields["event"], int(fields["id"]) if "id" in fields else None,
                          json.loads(fields["data"]), raw)
            if name is None or event.name == name:
                return event

    def close(self) -> None:
        self.sock.close()


def http_get(port: int, path: str, method: str = "GET", timeout: float = 10.0) -> tuple[int, dict, bytes]:
    """One request; (status, headers, body)."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
    try:
        sock.sendall(f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 0\r\n"
                     "Connection: close\r\n\r\n".encode())
        data = b""
        while True:
            chunk = sock.recv(1 << 16)
            if not chunk:
                break
            data += chunk
    finally:
        sock.close()
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = {k.strip().lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:] if ln)}
    return int(lines[0].split()[1]), headers, body
