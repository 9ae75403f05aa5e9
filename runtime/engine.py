"""The Engine: frames and dialogue turns in, one emotion and one robot expression per human turn out.

Usage::

    with Engine.from_bundle("bundle/") as engine:
        engine.push_frame(jpeg_bytes, timestamp=t, seq=n)           # frame receiver thread
        result = engine.on_turn("I got the job!", start=t0, end=t1) # turn thread
        result.emotion, result.probabilities, result.expression, result.timings

Times are seconds on the clock the robot stamps its frames and turns with. The Engine is the
public facade only: ``assembly.assemble`` builds its parts, ``turn.runner.TurnRunner`` runs a
turn, ``scheduling`` shares the two cores between the vision worker and a turn, and
``turn.dialogue.DialogueState`` owns the dialogue (docs/ARCHITECTURE.md has the diagram).

A turn's frames are those with ``start <= timestamp <= end`` (``start = end - duration`` when start
is None), sorted by timestamp whatever order they arrived in. No face in them: the turn is answered
from text alone with a note; never black images. Bad input never breaks the engine: a refused frame
raises FrameDecodeError from ``push_frame`` (counted: over its byte or pixel limit, a JPEG judged by
its header before any decode, a seq beyond 64 bits), a corrupt JPEG is counted by the worker, an
invalid turn raises TurnError (counted) and changes nothing. A turn's text and speaker are checked
where they enter (``ugotme.text_check``: no lone surrogates, no control characters but TAB, LF,
CR) and a robot turn must render with the prompt template before it is stored, so nothing in the
dialogue context can fail a later turn; a turn that fails for any reason (TurnError or an error
inside inference) leaves the context as it was.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Optional, Union

import numpy as np

from ugotme.runtime.assembly import assemble, warm_up
from ugotme.runtime.bundle.loader import Bundle, open_bundle
from ugotme.runtime.bundle.manifest import ROLE_FACE, Manifest
from ugotme.runtime.errors import TurnError, UGotMeError
from ugotme.runtime.frames.decode import decode_frame
from ugotme.runtime.frames.store import NeutralFaceError
from ugotme.runtime.options import EngineOptions, faces_fused
from ugotme.runtime.results import TurnResult
from ugotme.runtime.scheduling.probe import Probe, no_probe
from ugotme.runtime.stats import EngineStats
from ugotme.runtime.text.speculation import PartialCounters
from ugotme.runtime.turn.hints import UtteranceHint
from ugotme.runtime.turn.runner import TurnRunner
from ugotme.runtime.turn.window import finite_seconds, turn_window
from ugotme.runtime.vision.events import VisionListener

log = logging.getLogger(__name__)

Buffer = Union[bytes, bytearray, memoryview, np.ndarray]

__all__ = ["Engine", "EngineClosedError", "EngineOptions", "EngineStats", "NeutralFaceError", "faces_fused"]


class EngineClosedError(UGotMeError, RuntimeError):
    """The Engine was used after close()."""


class Engine:
    """One bundle's parts and the threads between them (see the module docstring)."""

    def __init__(self, bundle: Bundle, options: Optional[EngineOptions] = None, probe: Probe = no_probe) -> None:
        """probe: called at every yield point and lock boundary (the schedule fuzz test's delays)."""
        self.options = options = options or EngineOptions()
        self._parts = p = assemble(bundle, options, probe)
        self._runner = TurnRunner(p)
        self._closed = False
        if options.turn.warm_up:
            log.info("warm-up at %d tokens and %d face slots: %.0f ms", p.models.text_tokens, p.max_frames,
                     warm_up(p))
        if options.vision.worker:
            p.worker.start()
        if p.text_speculator is not None:
            p.text_speculator.start()
        log.info("engine ready: %s, max_frames=%d, text_tokens=%d (%s), worker=%s", self.bundle_version,
                 p.max_frames, p.models.text_tokens, bundle.manifest.fusion.padding, options.vision.worker)

    @classmethod
    def from_bundle(cls, path: Union[str, Path], options: Optional[EngineOptions] = None) -> "Engine":
        """Open the bundle folder (hashes and graphs checked against its manifest) and start.
        The face encoder is not loaded when its faces would not reach the fusion (use_faces)."""
        options = options or EngineOptions()
        manifest = Manifest.load(Path(path))
        skip = () if faces_fused(options.turn.use_faces, manifest) else (ROLE_FACE,)
        return cls(open_bundle(Path(path), options.bundle_options(), skip_roles=skip), options)

    @property
    def bundle_version(self) -> str:
        return self._parts.bundle.version

    @property
    def manifest(self) -> Manifest:
        return self._parts.bundle.manifest

    @property
    def loaded_graphs(self) -> list[str]:
        """The graph roles with a session (the face encoder is left out when it is not used)."""
        return list(self._parts.bundle.sessions)

    @property
    def untrained_components(self) -> list[str]:
        return list(self.manifest.untrained_components)

    @property
    def int8_fallbacks(self) -> list[str]:
        """Graph roles whose int8 file failed its self-check on this CPU (their fp32 graph runs)."""
        return self._parts.bundle.int8_fallbacks

    def _check_open(self) -> None:
        if self._closed:
            raise EngineClosedError("the Engine is closed")

    # --- frames and hints -------------------------------------------------------------------
    def push_frame(self, data: Buffer, timestamp: float, seq: int, fmt: str = "jpeg",
                   width: Optional[int] = None, height: Optional[int] = None) -> None:
        """Store one frame (copied once into the ring; never waits for inference).

        data: JPEG bytes or raw bgr8/rgb8 pixels (width*height*3 bytes), any bytes-like object;
        timestamp: acquisition time (s). Raises FrameDecodeError (counted) when refused,
        EngineClosedError after close().
        """
        self._check_open()
        self._parts.ring.push(data, timestamp, seq, fmt, width, height)

    def begin_utterance(self, start: float, person_id: Optional[str] = None) -> None:
        """A human utterance started at ``start`` (frame clock, s; the robot's VAD): the worker
        re-anchors its speculation there (against ``person_id``'s registered neutral face), so the
        turn ending this utterance reuses it. Raises TurnError for a bad start or person_id."""
        self._check_open()
        start = finite_seconds(start, "utterance start")
        if person_id is not None and (not isinstance(person_id, str) or not person_id):
            raise TurnError(f"person_id {person_id!r} must be a non-empty string")
        self._parts.dialogue.begin_utterance(UtteranceHint(start, person_id, explicit=True))

    def add_vision_listener(self, listener: VisionListener) -> None:
        """Call ``listener`` (on the worker thread; it must only store the value) with each processed
        frame's FrameVision: faces, active speaker, focus region."""
        self._parts.worker.add_listener(listener)

    # --- turns ------------------------------------------------------------------------------
    def on_partial(self, text: str, speaker: Optional[str] = None) -> None:
        """An interim transcript of the utterance being spoken (streaming ASR): its prompt is
        encoded speculatively (newest wins); returns at once. Raises TurnError when invalid."""
        self._check_open()
        p = self._parts
        turn = p.models.admit(text, speaker, False)
        if p.text_speculator is not None:
            p.text_speculator.submit(turn)
            if p.faces_fused:
                p.dialogue.partial_seen()

    def on_turn(self, text: str, start: Optional[float], end: float, speaker: Optional[str] = None,
                from_robot: bool = False, duration: Optional[float] = None,
                person_id: Optional[str] = None) -> TurnResult:
        """Answer one dialogue turn (see the module docstring). Raises TurnError when invalid,
        EngineClosedError after close()."""
        t0 = time.perf_counter()
        self._check_open()
        try:
            turn = self._parts.models.admit(text, speaker, from_robot)
            start, end = turn_window(start, end, duration)
        except TurnError:
            self._parts.tally.add(turn_errors=1)
            raise
        return self._runner.turn(turn, start, end, person_id, t0)

    # --- neutral faces, reset, stats, close ---------------------------------------------------
    def register_neutral(self, person_id: str, image: Buffer, fmt: str = "jpeg",
                         width: Optional[int] = None, height: Optional[int] = None) -> None:
        """Register ``person_id``'s neutral face from one image (the centred confident face).

        Raises FrameDecodeError for undecodable data and NeutralFaceError when no face qualifies.
        """
        self._check_open()
        if not isinstance(person_id, str) or not person_id:
            raise ValueError("person_id must be a non-empty string")
        self._runner.register_neutral(person_id, decode_frame(image, fmt, width, height,
                                                              self.options.vision.max_frame_pixels))
        log.info("registered neutral face for %r", person_id)

    def reset(self) -> None:
        """Start a new dialogue: forget the context (buffered frames are kept)."""
        self._check_open()
        self._runner.reset()
        log.info("dialogue reset")

    def stats(self) -> EngineStats:
        """A snapshot of every stage's counters (plain ints: the worker need not stop)."""
        p = self._parts
        partials = p.text_speculator.counters() if p.text_speculator is not None else PartialCounters()
        return EngineStats.merge(p.ring, p.store.counters, p.face_speculation.counters, p.tally.snapshot(),
                                 p.dialogue.counters(), p.worker.running, self.manifest.untrained_components,
                                 partials, frames_parked=p.scheduler.parks,
                                 graph_precision={r: g.precision for r, g in p.bundle.chosen.items()},
                                 int8_fallbacks=p.bundle.int8_fallbacks)

    def wait_idle(self, timeout: float = 10.0) -> bool:
        """Block until the worker has processed every frame pushed so far and every partial given
        is encoded or superseded (tests, offline runs)."""
        t0 = time.monotonic()
        p = self._parts
        ok = p.worker.wait_idle(timeout)
        if p.text_speculator is not None:
            ok = p.text_speculator.wait_idle(max(0.0, timeout - (time.monotonic() - t0))) and ok
        return ok

    def close(self) -> None:
        """Stop the threads and release the sessions (call it, or use ``with``)."""
        if self._closed:
            return
        self._closed = True
        p = self._parts
        if p.text_speculator is not None:
            p.text_speculator.stop()
        p.worker.stop()
        p.store.close()
        p.bundle.sessions.clear()

    def __enter__(self) -> "Engine":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
