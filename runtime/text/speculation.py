"""Speculative turns: the newest interim transcript's prompt encoded while the person still speaks.

Streaming ASR hands over partial transcripts (``Engine.on_partial``). ``TextSpeculator`` keeps the
newest one (a newer partial supersedes one not yet started and cancels the run for an older one:
only the newest can still become the final text) and encodes its prompt, with the
dialogue context as it is then, on its own thread and one-thread text-encoder session, beside the
vision worker. At most one run is in flight. A run may hold the cores instead (the worker parks, as
for a turn, and the run uses the turn path's two-thread session):
``hold`` "auto" does so when what this engine measured here says a run beside the worker would end
after the turn typically comes (the time from the newest partial to the turn), a run on both
cores sooner, and before more frames wait than the worker absorbs without striding
(``VisionWorker.hold_budget_ms``); ms per token are measured beside the worker, holding the cores,
and on the turn path. When the turn arrives the turn runner
``claim``s the encoding of the turn's exact prompt: it is reused only when the token ids and mask
are identical (a changed context or text simply misses); a run in flight for another prompt is
cancelled (``RunOptions.terminate``), so a wrong partial costs nothing but CPU. When the turn's
faces do not reach the fusion, the text-only fusion is run speculatively too and its
probabilities reused. Identical inputs give identical states, so a hit answers as the cold path.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import threading
import time
import typing
from dataclasses import dataclass
from typing import Callable, ContextManager, Iterator, Literal, Optional, Sequence

import numpy as np
import onnxruntime as ort

from ugotme.runtime.turn.fusion import Fusion
from ugotme.runtime.scheduling.probe import Probe, no_probe
from ugotme.runtime.text.prompt import Turn
from ugotme.runtime.text.encoder import TextEncoder
from ugotme.runtime.turn.models import Prompt, TextStates, TurnModels

log = logging.getLogger(__name__)

__all__ = ["TextSpeculator", "PartialCounters", "Speculated", "SpeculationSessions", "Pace", "HoldMode", "HOLD_MODES"]


@dataclass
class PartialCounters:
    """Counts of interim transcripts (owned by the TextSpeculator)."""

    partials_received: int = 0
    partials_encoded: int = 0  # speculative text-encoder runs completed
    partials_hit: int = 0  # human turns whose prompt equalled an encoded partial's
    partials_missed: int = 0  # human turns with partials but none encoded for their final prompt
    partials_superseded: int = 0  # replaced by a newer one (waiting, or its run cancelled), or overtaken by the turn
    partials_cancelled: int = 0  # runs in flight stopped at turn end because the turn's prompt differed
    partials_held: int = 0  # speculative runs that held the cores (the vision worker parked)


HoldMode = Literal["auto", "never", "always"]
HOLD_MODES: tuple[str, ...] = typing.get_args(HoldMode)


@dataclass
class Pace:
    """What the speculator measured on this machine (running means; None: not yet measured)."""

    lead_ms: Optional[float] = None  # the newest partial's arrival -> its turn
    beside_ms_per_token: Optional[float] = None  # speculative runs beside the vision worker
    held_ms_per_token: Optional[float] = None  # speculative runs holding the cores
    cold_ms_per_token: Optional[float] = None  # the turn path's own runs (both cores, spinning)


@dataclass(frozen=True)
class SpeculationSessions:
    """The speculator's sessions: its own text encoder for runs beside the worker (no spinning), the
    one for runs holding the cores (the turn path's: both cores, idle while no turn runs, and a
    turn's claim waits for the run; None: ``text``), and the fusion for the text-only answer (the
    turn path's too: a text-only fusion run is a few ms, a second session tens of MB; None: the
    faces reach the fusion, so the fusion waits for the turn's faces)."""

    text: TextEncoder
    fusion: Optional[Fusion]
    held_text: Optional[TextEncoder] = None


@dataclass(frozen=True)
class Speculated:
    """A finished speculative encoding: ``key`` of its prompt, the states, and the text-only
    probabilities (None when the faces reach the fusion)."""

    key: bytes
    states: TextStates
    probabilities: Optional[np.ndarray]


class TextSpeculator:
    """The speculation thread (``start()``), its sessions (made on the first partial) and its counters."""

    def __init__(self, models: TurnModels, context: Callable[[], Sequence[Turn]],
                 sessions: Callable[[], SpeculationSessions], face_dim: int, probe: Probe = no_probe,
                 try_hold: Optional[Callable[[], ContextManager[bool]]] = None, hold: HoldMode = "never",
                 hold_budget_ms: Callable[[], float] = lambda: math.inf) -> None:
        """context: the dialogue's previous turns, as an immutable copy (``DialogueState.context``);
        try_hold: holds the cores when nobody does (``Scheduler.try_hold``); hold: when a run uses it;
        hold_budget_ms: how long a hold may last before the worker strides (``VisionWorker.hold_budget_ms``)."""
        if hold not in HOLD_MODES:
            raise ValueError(f"hold {hold!r} not in {HOLD_MODES}")
        if hold != "never" and try_hold is None:
            raise ValueError(f"hold {hold!r} needs try_hold")
        self._models = models
        self._context = context
        self._probe = probe
        self._try_hold = try_hold
        self._hold_mode = hold
        self._hold_budget_ms = hold_budget_ms
        self._pace = Pace()
        self._make_sessions = sessions
        self._sessions: Optional[SpeculationSessions] = None
        self._no_faces = np.zeros((0, face_dim), np.float32)
        self._cond = threading.Condition()
        self._pending: Optional[Turn] = None  # the newest partial not yet started
        self._running: Optional[bytes] = None  # key of the run in flight
        self._running_turn: Optional[Turn] = None  # ... and its partial
        self._run_options: Optional[ort.RunOptions] = None
        self._run_started = 0.0  # perf_counter() when the run in flight started
        self._run_tokens = 0  # ... its prompt's tokens
        self._run_held = False  # ... whether it holds the cores
        self._partial_at: Optional[float] = None  # perf_counter() of the newest partial since the last turn
        self._done: Optional[Speculated] = None  # the last finished encoding
        self._busy = False  # the thread holds a partial (making sessions, tokenising, encoding)
        self._turn_active = False  # a turn holds the cores: no new run starts
        self._since_turn = 0  # partials received since the last human turn
        self._counters = PartialCounters()
        self._stop = False
        self._thread: Optional[threading.Thread] = None

    # --- any thread --------------------------------------------------------------------------
    def submit(self, turn: Turn) -> None:
        """Take a partial transcript (already admitted); never waits for inference. It supersedes
        the one waiting and cancels the run in flight for an older one (only the newest can still
        become the final text), unless it repeats that run's text."""
        self._probe("partial")
        with self._cond:
            c = self._counters
            c.partials_received += 1
            self._since_turn += 1
            self._partial_at = time.perf_counter()
            if self._running_turn == turn and self._pending is None:
                return  # the same hypothesis again: its run goes on
            if self._pending is not None:
                c.partials_superseded += 1
            elif self._run_options is not None and not self._run_options.terminate:
                self._run_options.terminate = True
                c.partials_superseded += 1
            self._pending = turn
            self._cond.notify_all()

    def start(self) -> None:
        """Start the speculation thread (it sleeps until the first partial; sessions are made then)."""
        self._thread = threading.Thread(target=self._loop, name="ugotme-speculate", daemon=True)
        self._thread.start()

    def counters(self) -> PartialCounters:
        with self._cond:
            return dataclasses.replace(self._counters)

    def wait_idle(self, timeout: float = 10.0) -> bool:
        """Block until no partial is pending or being encoded (tests, offline runs)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._pending is not None or self._busy:
                left = deadline - time.monotonic()
                if left <= 0 or self._stop:
                    return False
                self._cond.wait(min(left, 0.05))
        return True

    def stop(self, timeout: float = 5.0) -> None:
        with self._cond:
            self._stop = True
            if self._run_options is not None:
                self._run_options.terminate = True
            self._cond.notify_all()
            thread = self._thread
        if thread is not None:
            thread.join(timeout)

    # --- the turn thread ---------------------------------------------------------------------
    def claim(self, prompt: Prompt) -> tuple[Optional[Speculated], float]:
        """(Turn end, before the turn holds the cores.) The speculative encoding of exactly
        ``prompt`` (waiting for it, with the worker parked, when it is the run in flight and should
        end sooner than a run on both cores) or None; another run in flight is cancelled and
        waited for. A run's hold on the cores ends before this returns. No run starts until
        ``release``. Returns it and the ms waited."""
        t0 = time.perf_counter()
        self._probe("claim")
        with self._cond:
            self._turn_active = True
            had = self._since_turn > 0
            self._since_turn = 0
            if had and self._partial_at is not None:
                self._pace.lead_ms = _mean(self._pace.lead_ms, (t0 - self._partial_at) * 1e3)
            if self._pending is not None:  # arrived too late to be encoded before the turn
                self._pending = None
                self._counters.partials_superseded += 1
            if self._running is not None and self._run_options is not None and (
                    self._running != prompt.key or not self._worth_waiting()):
                self._run_options.terminate = True
            # the turn waits for its run: the worker parks meanwhile (a run holding the cores already has it parked)
            park = self._running is not None and not self._run_options_terminated() and not self._run_held
        with (self._try_hold() if park and self._try_hold is not None else contextlib.nullcontext(False)):
            with self._cond:
                while self._running is not None:  # the run's end notifies
                    self._cond.wait()
                done = self._done if self._done is not None and self._done.key == prompt.key else None
                if done is not None:
                    self._counters.partials_hit += 1
                elif had:
                    self._counters.partials_missed += 1
        return done, (time.perf_counter() - t0) * 1e3

    def _run_options_terminated(self) -> bool:
        """(Lock held.) The run in flight was told to stop."""
        return self._run_options is not None and bool(self._run_options.terminate)

    def _worth_waiting(self) -> bool:
        """(Lock held.) Whether the run in flight for the turn's prompt should end sooner than the
        turn path's own run would take (both cores): else it is cancelled and the turn goes cold.
        Without both figures yet: wait."""
        pace = self._pace
        rate = pace.held_ms_per_token if self._run_held else pace.beside_ms_per_token
        if rate is None or pace.cold_ms_per_token is None:
            return True
        left = rate * self._run_tokens - (time.perf_counter() - self._run_started) * 1e3
        return left <= pace.cold_ms_per_token * self._run_tokens

    def note_cold(self, encode_ms: float, tokens: int) -> None:
        """(Turn end.) The turn path encoded a prompt of ``tokens`` itself in ``encode_ms``."""
        with self._cond:
            self._pace.cold_ms_per_token = _mean(self._pace.cold_ms_per_token, encode_ms / max(1, tokens))

    @contextlib.contextmanager
    def pause(self) -> Iterator[None]:
        """(Turn runner: a neutral-face registration.) No run in flight, none starting, until the
        block ends: the cores are free for ``Scheduler.hold``."""
        with self._cond:
            self._turn_active = True
            if self._run_options is not None and not self._run_options.terminate:
                self._run_options.terminate = True
                self._counters.partials_superseded += 1
            while self._running is not None:
                self._cond.wait()
        try:
            yield
        finally:
            self.release()

    def _wants_hold(self, tokens: int, budget_ms: float) -> bool:
        """(Lock held.) Whether a run of ``tokens`` holds the cores (``hold``; see the module docstring):
        "auto" only when it is expected to end within ``budget_ms`` (the worker would stride after
        that); without the figures yet, beside the worker (so they get measured)."""
        if self._hold_mode != "auto":
            return self._hold_mode == "always"
        pace = self._pace
        if pace.lead_ms is None or pace.beside_ms_per_token is None:
            return False
        beside = pace.beside_ms_per_token * tokens
        if beside <= pace.lead_ms:
            return False
        rate = pace.held_ms_per_token if pace.held_ms_per_token is not None else pace.cold_ms_per_token
        held = rate * tokens if rate is not None else beside / 2  # not yet measured: about both cores' worth
        return held < beside and held <= budget_ms

    def release(self) -> None:
        """(Turn end.) The turn is answered: speculation may run again."""
        with self._cond:
            self._turn_active = False
            self._cond.notify_all()

    # --- the speculation thread --------------------------------------------------------------
    def _next(self) -> Optional[Turn]:
        with self._cond:
            while not self._stop and (self._pending is None or self._turn_active):
                self._cond.wait()
            if self._stop:
                return None
            turn, self._pending = self._pending, None
            self._busy = True
            return turn

    def _loop(self) -> None:
        while True:
            turn = self._next()
            if turn is None:
                return
            try:
                if self._sessions is None:
                    t = time.perf_counter()
                    self._sessions = self._make_sessions()
                    log.info("speculation sessions ready in %.0f ms", (time.perf_counter() - t) * 1e3)
                self._run(turn, self._sessions)
            except Exception:
                log.exception("speculative encoding failed")
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()

    def _run(self, turn: Turn, sessions: SpeculationSessions) -> None:
        prompt = self._models.prompt(turn, self._context())  # the context as it is now (a copy)
        budget_ms = self._hold_budget_ms() if self._hold_mode == "auto" else math.inf
        options = ort.RunOptions()
        self._probe("speculate")
        with self._cond:
            if self._turn_active or self._stop:  # the turn overtook it: its own prompt is encoded
                self._counters.partials_superseded += 1
                return
            if self._done is not None and self._done.key == prompt.key:
                return  # the same prompt again (a repeated partial)
            tokens = prompt.tokens
            wants_hold = self._wants_hold(tokens, budget_ms)
            self._running, self._running_turn, self._run_options = prompt.key, turn, options
            self._run_started, self._run_tokens, self._run_held = time.perf_counter(), tokens, False
        done: Optional[Speculated] = None
        held = False
        try:
            # a turn takes the cores only after its claim, which waits for this run; the hold
            # fails when that claim parked the worker first (the run then goes on beside it)
            with (self._try_hold() if wants_hold and self._try_hold is not None
                  else contextlib.nullcontext(False)) as held:
                if held:
                    with self._cond:
                        self._run_held = True
                encoder = sessions.held_text if held and sessions.held_text is not None else sessions.text
                states = self._models.encode(prompt, encoder, options)
                probs = (self._models.fuse(states, self._no_faces, sessions.fusion)
                         if sessions.fusion is not None and not options.terminate else None)
            done = Speculated(prompt.key, states, probs)
        except Exception as exc:  # onnxruntime raises its own types when terminated
            if not options.terminate:
                raise
            log.debug("speculative run cancelled: %s", exc)
        finally:
            with self._cond:  # the cores are released (above) before the turn is told the run ended
                if options.terminate:  # told to stop (under this lock) but it ended first: dropped,
                    done = None  # as counted (superseded by a newer partial, or cancelled)
                superseded = self._pending is not None  # a newer partial cancelled it (counted then)
                self._running = self._running_turn = self._run_options = None
                self._counters.partials_held += int(held)
                if done is not None:
                    self._done = done
                    self._counters.partials_encoded += 1
                    per_token = done.states.encode_ms / tokens
                    if held:
                        self._pace.held_ms_per_token = _mean(self._pace.held_ms_per_token, per_token)
                    else:
                        self._pace.beside_ms_per_token = _mean(self._pace.beside_ms_per_token, per_token)
                elif options.terminate and not superseded:
                    self._counters.partials_cancelled += 1
                self._cond.notify_all()


def _mean(mean: Optional[float], value: float, weight: float = 0.2) -> float:
    """An exponential running mean (the first value starts it)."""
    return value if mean is None else (1.0 - weight) * mean + weight * value
