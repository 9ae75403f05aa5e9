"""``ReviewView``: the operator page over a recorded session (``ugotme review DIR``), for labelling.

The same HTTP server, token rule and page as the live view; the stream opens with the whole
session (hello, then every turn as recorded, each with the recorded frames in its window) and
then only carries labels. ``GET /frame?i=N`` returns the session's frame N (receipt order) as
JPEG; the page draws the boxes of the faces each turn used (``faces_used``) over it.
"""

from __future__ import annotations

import bisect
import itertools
import logging
import threading
from dataclasses import dataclass, field
from http import HTTPStatus
from pathlib import Path
from typing import Any, Optional
from urllib.parse import quote

from ugotme import __version__

from ..observers import FrameReceived
from ..recording_format import FRAMES_FILE
from ..recording_reader import RecordedSession, read_session
from .access import ViewOptions
from .clients import Clients, Outbox
from .events import EVENT_HELLO, EVENT_TURN, jpeg_of
from .http import Reply, ViewHTTPServer
from .labelling import EVENT_LABEL, LabelRoute, SessionDesk
from .sse import sse_event

log = logging.getLogger(__name__)

__all__ = ["ReviewOptions", "ReviewView", "review_turn_data", "FRAME_PATH", "REVIEW_MODE"]

FRAME_PATH = "/frame"
REVIEW_MODE = "review"


@dataclass(frozen=True)
class ReviewOptions:
    """session: the session folder; view: where the page listens (port 0: any free one);
    annotator: the name stored with each label."""

    session: Path
    annotator: str
    view: ViewOptions = field(default_factory=lambda: ViewOptions(port=0))


def _by_stamp(session: RecordedSession) -> tuple[list[float], list[int]]:
    order = sorted(range(len(session.frames)), key=lambda i: session.frames[i].stamp)
    return [session.frames[i].stamp for i in order], order


def review_turn_data(record: dict[str, Any], session: RecordedSession,
                     by_stamp: Optional[tuple[list[float], list[int]]] = None) -> dict[str, Any]:
    """A turn event of a recorded turn line: as the live view's (``turn_data``), plus ``frames``: the
    recorded frames inside the turn's window, each ``[index (receipt order), seq, stamp]``, in stamp
    order (``by_stamp``: the session's frames sorted by stamp, computed once for many turns)."""
    reply = record.get("reply") if isinstance(record.get("reply"), dict) else {}
    result = {"probabilities": {}, "timings": {}, "notes": [], "faces_used": [], **reply,
              "turn_id": record.get("id")}
    window = result.get("window")
    frames: list[list[Any]] = []
    if (isinstance(window, (list, tuple)) and len(window) == 2
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in window)):
        stamps, order = by_stamp if by_stamp is not None else _by_stamp(session)
        lo, hi = float(window[0]), float(window[1])
        frames = [[i, session.frames[i].seq, session.frames[i].stamp]
                  for i in order[bisect.bisect_left(stamps, lo):bisect.bisect_right(stamps, hi)]]
    return {key: record.get(key) for key in ("text", "speaker", "from_robot", "start", "end", "duration",
                                              "person_id", "received_at", "answered_at")} | {
        "result": result, "frames": frames}


class _FrameRoute:
    """``GET /frame?i=N``: one recorded frame as JPEG (raw formats encoded here)."""

    post_paths: tuple[str, ...] = ()

    def __init__(self, session: RecordedSession) -> None:
        self.session = session
        self._lock = threading.Lock()

    def post(self, path: str, body: bytes) -> Optional[Reply]:
        return None

    def get(self, path: str, query: dict[str, list[str]]) -> Optional[Reply]:
        if path != FRAME_PATH:
            return None
        try:
            i = int((query.get("i") or [""])[0])
        except ValueError:
            i = -1
        if not 0 <= i < len(self.session.frames):
            return Reply(HTTPStatus.NOT_FOUND, "text/plain; charset=utf-8", b"no such frame\n")
        f = self.session.frames[i]
        with self._lock, open(self.session.path / FRAMES_FILE, "rb") as fh:
            fh.seek(f.offset)
            data = fh.read(f.length)
        jpeg = jpeg_of(FrameReceived(f.seq, f.stamp, f.fmt, f.width, f.height, data, f.received_at))
        if jpeg is None:
            return Reply(HTTPStatus.UNPROCESSABLE_ENTITY, "text/plain; charset=utf-8", b"frame not decodable\n")
        return Reply(HTTPStatus.OK, "image/jpeg", jpeg)


class ReviewView:
    """Serves one recorded session for labelling; ``start()`` binds, ``close()`` stops every thread."""

    def __init__(self, options: ReviewOptions) -> None:
        self.options = options
        self.session = read_session(options.session)
        self.desk = SessionDesk(self.session.path, options.annotator)
        by_stamp = _by_stamp(self.session)
        self._turns = [review_turn_data(t, self.session, by_stamp) for t in self.session.turns]
        self._clients = Clients(options.view.max_clients, options.view.queue_events)
        self._ids = itertools.count(1)
        self._lock = threading.Lock()  # a label event goes out to every page registered so far
        self._http: Optional[ViewHTTPServer] = None
        self._thread: Optional[threading.Thread] = None

    def _hello(self) -> dict[str, Any]:
        meta, bundle = self.session.meta, self.session.meta.get("bundle") or {}
        human = sum(1 for t in self.session.turns if not t.get("from_robot"))
        return {"server": str(meta.get("server") or f"ugotme {__version__}"), "mode": REVIEW_MODE,
                "bundle_version": str(bundle.get("version", "")) if isinstance(bundle, dict) else "",
                "untrained_components": [], "labels": list(self.desk.labels), "max_fps": 0,
                "labelling": self.desk.status(),
                "review": {"session": self.session.path.name, "frames": len(self.session.frames),
                           "turns": len(self.session.turns), "human_turns": human, "torn": self.session.torn}}

    def _connect(self) -> Outbox:
        with self._lock:
            hello = sse_event(EVENT_HELLO, next(self._ids), self._hello())
            turns = [sse_event(EVENT_TURN, next(self._ids), t) for t in self._turns]
            return self._clients.open([hello, *turns])

    def _publish_label(self, data: dict[str, Any]) -> None:
        with self._lock:
            self._clients.broadcast(sse_event(EVENT_LABEL, next(self._ids), data))

    def start(self) -> "ReviewView":
        if self._http is not None:
            raise RuntimeError("review already started")
        routes = [LabelRoute(self.desk, self._publish_label), _FrameRoute(self.session)]
        self._http = ViewHTTPServer(self.options.view, self._clients, self._connect, routes=routes)
        self._thread = threading.Thread(target=self._http.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="ugotme-review-http", daemon=True)
        self._thread.start()
        log.info("reviewing %s at %s", self.session.path, self.url)
        return self

    @property
    def port(self) -> int:
        if self._http is None:
            raise RuntimeError("review not started")
        return int(self._http.server_address[1])

    @property
    def url(self) -> str:
        host = self.options.view.host
        host = f"[{host}]" if ":" in host else host
        token = self.options.view.token
        return f"http://{host}:{self.port}/" + (f"?token={quote(token, safe='')}" if token else "")

    def close(self, timeout: float = 5.0) -> None:
        http = self._http
        if http is None:
            return
        http.stopping.set()
        self._clients.close()
        http.shutdown()
        http.wake_all()
        http.server_close()
        if self._thread is not None:
            self._thread.join(timeout)
        self._http = None
