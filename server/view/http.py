"""The view's HTTP side (standard library ``http.server``): the page and its script and style from
the package, ``/events``, the Server-Sent Events stream, and the owner's ``Route`` objects (the
label posts, a recording's frames). One thread accepts; each request runs on its own thread (a
browser's stream thread only writes its own outbox, with a send timeout)."""

from __future__ import annotations

import json
import logging
import socket
import threading
from dataclasses import dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any, Callable, Optional, Protocol, Sequence
from urllib.parse import parse_qs, quote, urlsplit

from ugotme.wire.security import is_loopback

from .access import ViewOptions, token_ok
from .clients import Clients, Outbox, TooManyClients
from .sse import KEEPALIVE, retry_line

log = logging.getLogger(__name__)

__all__ = ["ViewHTTPServer", "STATIC_FILES", "static_bytes", "Reply", "Route"]

# path -> (file in static/, content type)
STATIC_FILES: dict[str, tuple[str, str]] = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/view.js": ("view.js", "text/javascript; charset=utf-8"),
    "/label.js": ("label.js", "text/javascript; charset=utf-8"),
    "/view.css": ("view.css", "text/css; charset=utf-8"),
}
EVENTS_PATH = "/events"
_QUERY_MARK = "{{query}}"  # in index.html: where the token query goes on the page's own links
_SECURITY_HEADERS = {
    "Cache-Control": "no-store",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",  # the token is in the URL: never hand it on
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; object-src 'none'; "
                               "frame-ancestors 'none'",
}


_MAX_POST_BYTES = 64 * 1024


@dataclass(frozen=True)
class Reply:
    """One HTTP answer of a route."""

    status: HTTPStatus
    ctype: str
    body: bytes

    @classmethod
    def json(cls, status: HTTPStatus, data: Any) -> "Reply":
        return cls(status, "application/json; charset=utf-8",
                   json.dumps(data, ensure_ascii=False, allow_nan=False).encode("utf-8"))


class Route(Protocol):
    """Extra paths: each returns None for a path it does not serve; ``post_paths`` are those it
    takes POSTs on."""

    post_paths: tuple[str, ...]

    def get(self, path: str, query: dict[str, list[str]]) -> Optional[Reply]: ...

    def post(self, path: str, body: bytes) -> Optional[Reply]: ...


def _loopback_host(host: str) -> bool:
    """Whether a Host header names this machine's loopback (``127.0.0.1:5562``, ``localhost``, ``[::1]``)."""
    name = urlsplit(f"//{host}").hostname or ""
    return name == "localhost" or is_loopback(name)


def static_bytes(name: str) -> bytes:
    """A file shipped in the package's ``static/`` folder."""
    return resources.files("ugotme.server.view").joinpath("static", name).read_bytes()


class ViewHTTPServer(ThreadingHTTPServer):
    """Serves the page and the event stream; ``connect`` registers a new browser and returns its
    outbox, already holding its opening events (raises TooManyClients when full)."""

    daemon_threads = True
    block_on_close = True  # server_close() joins the request threads (each ends within its timeouts)

    def __init__(self, options: ViewOptions, clients: Clients, connect: Callable[[], Outbox],
                 routes: Sequence[Route] = ()) -> None:
        self.options = options
        self.clients = clients
        self.connect = connect
        self.routes = list(routes)
        self.stopping = threading.Event()
        query = f"?token={quote(options.token, safe='')}" if options.token else ""
        self.pages = {path: static_bytes(name).replace(_QUERY_MARK.encode(), query.encode())
                      for path, (name, _) in STATIC_FILES.items()}
        self._conns: set[socket.socket] = set()
        self._conns_lock = threading.Lock()
        if ":" in options.host:
            self.address_family = socket.AF_INET6
        super().__init__((options.host, options.port), _Handler)

    def track(self, conn: socket.socket, on: bool) -> None:
        with self._conns_lock:
            (self._conns.add if on else self._conns.discard)(conn)

    def wake_all(self) -> None:
        """Unblock every request thread (closing down): shut their sockets."""
        with self._conns_lock:
            conns = list(self._conns)
        for conn in conns:
            try:
                conn.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass  # already gone


class _Handler(BaseHTTPRequestHandler):
    server: ViewHTTPServer
    server_version = "ugotme-view"

    def setup(self) -> None:
        self.timeout = self.server.options.send_timeout_s  # bounds reads and writes alike
        super().setup()
        self.server.track(self.connection, True)

    def finish(self) -> None:
        try:
            super().finish()
        finally:
            self.server.track(self.connection, False)

    def log_message(self, format: str, *args: object) -> None:
        log.debug("%s %s", self.address_string(), format % args)

    def do_GET(self) -> None:
        url = urlsplit(self.path)
        token = (parse_qs(url.query).get("token") or [None])[0]
        if not token_ok(self.server.options.token, token):
            self._plain(HTTPStatus.FORBIDDEN, "forbidden: this view needs its token (?token=...)")
            return
        if url.path == EVENTS_PATH:
            self._stream()
        elif url.path in STATIC_FILES or url.path == "/index.html":
            path = "/" if url.path == "/index.html" else url.path
            self._send(HTTPStatus.OK, STATIC_FILES[path][1], self.server.pages[path])
        else:
            query = parse_qs(url.query)
            for route in self.server.routes:
                reply = route.get(url.path, query)
                if reply is not None:
                    self._send(reply.status, reply.ctype, reply.body)
                    return
            self._plain(HTTPStatus.NOT_FOUND, "not found")

    def do_POST(self) -> None:
        """A route's POST: JSON only (a cross-site form cannot send it without the browser asking
        first), from this page's own origin when the browser names one, with the token."""
        self.close_connection = True  # a refused body is never read: no second request on this socket
        url = urlsplit(self.path)
        token = (parse_qs(url.query).get("token") or [None])[0]
        if not token_ok(self.server.options.token, token):
            self._plain(HTTPStatus.FORBIDDEN, "forbidden: this view needs its token (?token=...)")
            return
        if not any(url.path in r.post_paths for r in self.server.routes):
            self._plain(HTTPStatus.METHOD_NOT_ALLOWED, "nothing to post here")
            return
        origin, host = self.headers.get("Origin"), self.headers.get("Host") or ""
        if origin is not None and origin != f"http://{host}":
            self._plain(HTTPStatus.FORBIDDEN, "forbidden: posts come from the view's own page")
            return
        if self.server.options.token is None and not _loopback_host(host):  # a DNS-rebound name
            self._plain(HTTPStatus.FORBIDDEN, "forbidden: a view without a token takes posts for a loopback host only")
            return
        ctype = (self.headers.get("Content-Type") or "").split(";")[0].strip().lower()
        try:
            length = int(self.headers.get("Content-Length") or "0")
        except ValueError:
            length = -1
        if length < 0 or length > _MAX_POST_BYTES:
            self._plain(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, "body too large (or no Content-Length)")
            return
        if ctype != "application/json":
            self._plain(HTTPStatus.UNSUPPORTED_MEDIA_TYPE, "send application/json")
            return
        body = self.rfile.read(length) if length else b""
        for route in self.server.routes:
            reply = route.post(url.path, body)
            if reply is not None:
                self._send(reply.status, reply.ctype, reply.body)
                return
        self._plain(HTTPStatus.METHOD_NOT_ALLOWED, "nothing to post here")

    def do_PUT(self) -> None:
        self._plain(HTTPStatus.METHOD_NOT_ALLOWED, "the view takes GET and, for labels, POST")

    do_DELETE = do_PATCH = do_PUT

    def _headers(self, status: HTTPStatus, ctype: str, length: Optional[int]) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        if length is not None:
            self.send_header("Content-Length", str(length))
        for name, value in _SECURITY_HEADERS.items():
            self.send_header(name, value)
        self.end_headers()

    def _send(self, status: HTTPStatus, ctype: str, body: bytes) -> None:
        self._headers(status, ctype, len(body))
        self.wfile.write(body)

    def _plain(self, status: HTTPStatus, text: str) -> None:
        self._send(status, "text/plain; charset=utf-8", (text + "\n").encode())

    def _stream(self) -> None:
        try:
            box = self.server.connect()
        except TooManyClients:
            self._plain(HTTPStatus.SERVICE_UNAVAILABLE, "too many viewers: close another view first")
            return
        slow = False
        try:
            self._headers(HTTPStatus.OK, "text/event-stream; charset=utf-8", None)
            self.wfile.write(retry_line())
            self._pump(box)
        except socket.timeout:
            slow = True
            log.info("view: %s accepted nothing for %.1f s; disconnected", self.address_string(),
                     self.server.options.send_timeout_s)
        except OSError as exc:  # the browser went away (or close() shut the socket)
            log.debug("view stream to %s ended: %s", self.address_string(), exc)
        finally:
            self.server.clients.release(box, slow=slow)
            self.close_connection = True

    def _pump(self, box: Outbox) -> None:
        keepalive = self.server.options.keepalive_s
        while not self.server.stopping.is_set():
            chunks = box.take(keepalive)
            if box.closed:
                return
            self.wfile.write(b"".join(chunks) if chunks else KEEPALIVE)
