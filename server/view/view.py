"""``OperatorView``: the server's observer that serves the live operator page.

Threads: ``ugotme-view-http`` accepts requests (one more thread per request, a browser's event
stream included); ``ugotme-view-publish`` turns what the observer stored into SSE events at most
``max_fps`` frames a second, pushes turns as they come and the figures every ``figures_every_s``.
The observer methods (server threads) only store; ``close()`` ends every view thread.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections import deque
from typing import Any, Callable, Optional
from urllib.parse import quote

from ugotme.runtime.vision.events import FrameVision

from ..observers import DialogueReset, FrameReceived, TurnAnswered, UtteranceBegan
from .access import ViewOptions
from .clients import ClientCounts, Clients, Outbox
from .events import (EVENT_FIGURES, EVENT_FRAME, EVENT_HELLO, EVENT_RESET, EVENT_TURN, Figures, frame_data,
                     hello_data, reset_data, turn_data)
from .http import ViewHTTPServer
from .labelling import EVENT_LABEL, LabelDesk, LabelRoute, NoDesk
from .sse import sse_event
from .state import ViewState

log = logging.getLogger(__name__)

__all__ = ["OperatorView"]


class OperatorView:
    """The live operator view. ``start()`` binds (port 0: a free one); ``attach()`` tells it how
    to ask the server for its counters and description; the server calls the observer methods
    and ``close()`` (or the owner does, for a view never given to a server). ``desk``: where the
    page's labels of human turns go (default: labelling off, the server does not record)."""

    def __init__(self, options: Optional[ViewOptions] = None, desk: Optional[LabelDesk] = None) -> None:
        self.options = opts = options or ViewOptions()
        self.desk: LabelDesk = desk if desk is not None else NoDesk(
            "not recording: labels are kept beside a recording (serve --record DIR)")
        self._state = ViewState()
        self._clients = Clients(opts.max_clients, opts.queue_events)
        self._stats: Callable[[], dict[str, Any]] = dict
        self._info: Callable[[], Any] = lambda: None
        # Held while an event joins the history and goes out, and while a browser is registered
        # with the history so far: each browser sees every event exactly once, in order.
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self._history: deque[bytes] = deque(maxlen=opts.history_turns)
        self._last_frame: Optional[bytes] = None
        self._last_figures: Optional[bytes] = None
        self._frames_shown = 0
        self._http: Optional[ViewHTTPServer] = None
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()

    # --- wiring --------------------------------------------------------------------------------
    def attach(self, stats: Callable[[], dict[str, Any]], info: Callable[[], Any]) -> None:
        """``stats``: the server's snapshot (``Server.snapshot``); ``info``: its description
        (``Server.info``: bundle version, untrained components, labels)."""
        self._stats, self._info = stats, info

    def start(self) -> "OperatorView":
        if self._http is not None:
            raise RuntimeError("view already started")
        self._http = ViewHTTPServer(self.options, self._clients, self._connect,
                                    routes=[LabelRoute(self.desk, self._publish_label)])
        self._threads = [
            threading.Thread(target=self._http.serve_forever, kwargs={"poll_interval": 0.2},
                             name="ugotme-view-http", daemon=True),
            threading.Thread(target=self._publish_loop, name="ugotme-view-publish", daemon=True)]
        for t in self._threads:
            t.start()
        log.info("operator view at %s", self.url)
        return self

    @property
    def port(self) -> int:
        if self._http is None:
            raise RuntimeError("view not started")
        return int(self._http.server_address[1])

    @property
    def url(self) -> str:
        """The page's address, with its token when it has one."""
        host = self.options.host
        host = f"[{host}]" if ":" in host else host
        query = f"?token={quote(self.options.token, safe='')}" if self.options.token else ""
        return f"http://{host}:{self.port}/{query}"

    def counts(self) -> ClientCounts:
        return self._clients.counts()

    # --- Observer (server threads: store and return) ---------------------------------------------
    def on_frame(self, frame: FrameReceived) -> None:
        self._state.add_frame(frame)

    def on_vision(self, vision: FrameVision) -> None:
        self._state.add_vision(vision)

    def on_turn(self, turn: TurnAnswered) -> None:
        self._state.add_event(turn)

    def on_reset(self, reset: DialogueReset) -> None:
        self._state.add_event(reset)

    def on_utterance(self, hint: UtteranceBegan) -> None:
        """Utterance hints are not shown on the page."""

    def close(self, timeout: float = 5.0) -> None:
        """Stop publishing, end every browser's stream, stop listening; joins the view's threads."""
        self._stop.set()
        http = self._http
        if http is None:
            return
        http.stopping.set()
        self._clients.close()
        http.shutdown()  # returns once serve_forever has stopped
        http.wake_all()
        http.server_close()  # joins the request threads
        for t in self._threads:
            t.join(timeout)
            if t.is_alive():
                log.warning("view thread %s did not stop within %.1f s", t.name, timeout)
        self._http = None

    # --- publisher thread ------------------------------------------------------------------------
    def _event(self, name: str, data: Any) -> bytes:
        return sse_event(name, next(self._ids), data)

    def _connect(self) -> Outbox:
        """A new browser's outbox, opening with hello, the dialogue so far, the last figures and
        frame (raises TooManyClients)."""
        hello = self._event(EVENT_HELLO, {**hello_data(self._info(), self.options.max_fps),
                                          "labelling": self.desk.status()})
        with self._lock:
            rest = [e for e in (self._last_figures, self._last_frame) if e is not None]
            return self._clients.open([hello, *self._history, *rest])

    def _publish_loop(self) -> None:
        period = 1.0 / self.options.max_fps
        figures = Figures(lambda: self._stats())  # looked up each time: attach() may come after start()
        next_figures = time.monotonic()
        while not self._stop.wait(period):
            try:
                self._publish_dialogue()
                self._publish_frame()
                if time.monotonic() >= next_figures:
                    next_figures = time.monotonic() + self.options.figures_every_s
                    self._publish_figures(figures)
            except Exception:  # the view must never take the server down; it logs and goes on
                log.exception("view publisher failed; continuing")

    def _publish_label(self, data: dict[str, Any]) -> None:
        """A label stored from some page: every open page shows it (a late page reads it in hello)."""
        event = self._event(EVENT_LABEL, data)
        with self._lock:
            self._clients.broadcast(event)

    def _publish_dialogue(self) -> None:
        for item in self._state.take_events():
            event = (self._event(EVENT_TURN, turn_data(item)) if isinstance(item, TurnAnswered)
                     else self._event(EVENT_RESET, reset_data(item)))
            with self._lock:
                self._history.append(event)
                self._clients.broadcast(event)

    def _publish_frame(self) -> None:
        if not self._clients.connected():
            return  # nobody watching: no encoding (a browser that connects gets the next tick's frame)
        pick = self._state.pick_frame()
        data = frame_data(pick) if pick is not None else None
        if data is None:
            return
        event = self._event(EVENT_FRAME, data)
        with self._lock:
            self._last_frame = event
            self._frames_shown += 1
            self._clients.broadcast_frame(event)

    def _publish_figures(self, figures: Figures) -> None:
        with self._lock:
            shown = self._frames_shown
        data = figures.compute(self._clients.counts(), shown)
        if data is None:
            return
        event = self._event(EVENT_FIGURES, data)
        with self._lock:
            self._last_figures = event
            self._clients.broadcast(event)
