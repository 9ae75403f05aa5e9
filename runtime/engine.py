"""The Engine: frames and dialogue turns in, one emotion and one robot expression per human turn out.

Usage::

    with Engine.from_bundle("bundle/") as engine:
        engine.push_frame(jpeg_bytes, timestamp=t, seq=n)           # frame receiver thread
        result = engine.on_turn("I got the job!", start=t0, end=t1) # turn thread
        result.emotion, result.probabilities, result.expression, result.timings

Times are seconds on the clock the robot stamps its frames and turns with. The Engine wires the
stages together (docs/ARCHITECTURE.md has the diagram):

* a frame: ``push_frame`` -> ``FrameRing`` (the frame check, one copy, never waits) ->
  ``VisionWorker`` (its thread) -> ``Speculation`` -> ``FrameStore`` (decode, detect, track, crop,
  encode per slot);
* a human turn: the worker parks at once (mid-frame at a checkpoint) -> ``TurnPath.prompt`` ->
  the speculative encoding of that exact prompt (``TextSpeculator``, from interim transcripts)
  or the text encoder on both cores -> the worker's frame in flight finished, the vision lock
  (bounded: or the worker kept parked, that frame left out of the turn, ``_hold_vision``) ->
  ``turn_faces`` over the window's frames (the tail the worker had not reached, bounded under load;
  only counted when faces do not reach the fusion, whose text-only answer came first) ->
  ``TurnPath.answer`` (fusion, policy) -> one ``TurnResult``; robot turns join the dialogue
  context and are answered at once;
* partials: ``on_partial`` hands an interim transcript to the ``TextSpeculator`` (its thread, one
  core) and returns at once; with faces fused the worker then encodes each crop as it comes, so the
  turn finds no batch of crops left;
* hints: ``begin_utterance`` and every turn's end post to the ``HintBoard``; the worker re-anchors
  its speculation on them, and a turn starting within ``hint_tolerance`` of one starts there, so
  its streamed embeddings are reused (the result equals the no-worker path's for the same frames).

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

import dataclasses
import logging
import threading
import time
from pathlib import Path
from typing import Optional, Union

import numpy as np

from ugotme.runtime.vision.active_speaker import TrackOptions
from ugotme.runtime.bundle.loader import Bundle, open_bundle
from ugotme.runtime.options import EngineOptions, faces_fused
from ugotme.runtime.stats import EngineStats, TurnTally
from ugotme.runtime.errors import TurnError, UGotMeError
from ugotme.runtime.vision.face_encoder import FaceEncoder
from ugotme.runtime.vision.face_preprocess import FacePreprocessor, NeutralNormaliser
from ugotme.runtime.frames.store import FrameStore, NeutralFaceError
from ugotme.runtime.frames.decode import decode_frame
from ugotme.runtime.bundle.manifest import ROLE_FACE, ROLE_TEXT, Manifest
from ugotme.runtime.vision.mtcnn import DetectorOptions, FaceDetector
from ugotme.runtime.notes import Note, NoteCode
from ugotme.runtime.turn.policy import ExpressionPolicy
from ugotme.runtime.results import StageTimings, TurnResult
from ugotme.runtime.frames.ring import FrameRing
from ugotme.runtime.bundle.sessions import SessionOptions, make_session
from ugotme.runtime.vision.face_speculation import Speculation
from ugotme.runtime.text.prompt import Turn
from ugotme.runtime.text.encoder import TextEncoder
from ugotme.runtime.text.speculation import PartialCounters, SpeculationSessions, TextSpeculator
from ugotme.runtime.vision.turn_faces import TurnFaceRequest, face_notes, turn_faces
from ugotme.runtime.turn.models import TextStates, TurnPath
from ugotme.runtime.turn.window import finite_seconds, turn_window
from ugotme.runtime.turn.hints import HintBoard, HintMatch, UtteranceHint
from ugotme.runtime.vision.events import VisionListener
from ugotme.runtime.scheduling.worker import Pause, VisionWorker, WorkerOptions

log = logging.getLogger(__name__)

Buffer = Union[bytes, bytearray, memoryview, np.ndarray]

__all__ = ["Engine", "EngineClosedError", "EngineOptions", "EngineStats", "NeutralFaceError", "faces_fused"]


class EngineClosedError(UGotMeError, RuntimeError):
    """The Engine was used after close()."""


class Engine:
    """One bundle's stages and the threads between them (see the module docstring)."""

    def __init__(self, bundle: Bundle, options: Optional[EngineOptions] = None) -> None:
        self.options = options = options or EngineOptions()
        self._bundle = bundle
        m = bundle.manifest
        self._pre = FacePreprocessor(m.face)
        encoder = (FaceEncoder(bundle.sessions[ROLE_FACE], m.graphs[ROLE_FACE], max_batch=options.encode_batch)
                   if ROLE_FACE in bundle.sessions else None)
        self._detector = FaceDetector.from_bundle(bundle, DetectorOptions(detect_max_side=options.detect_max_side))
        self._track_options = TrackOptions.from_config(m.face, iou_threshold=options.track_iou,
                                                       max_lost_frames=options.track_max_lost)
        self._faces_into_fusion = faces_fused(options.use_faces, m)
        if self._faces_into_fusion and encoder is None:
            raise UGotMeError(f"use_faces={options.use_faces!r} needs the face encoder, but the bundle "
                              "was opened without it")
        if options.use_faces == "auto" and not self._faces_into_fusion:
            log.warning("face encoder untrained: faces are detected but turns are answered from text "
                        "alone; the face encoder is not %s (use_faces='always' overrides)",
                        "loaded" if encoder is None else "run")
        max_frames = min(options.max_frames or m.face.max_frames, m.fusion.max_frames)
        self._ring = FrameRing(options.ring_capacity, options.max_frame_bytes, options.max_frame_pixels)
        # Faces that the fusion will not see are detected and counted but never encoded.
        self._store = FrameStore(self._ring, self._detector, self._pre, encoder, self._track_options,
                                 NeutralNormaliser(m.face), encode=self._faces_into_fusion,
                                 face_dim=int(m.graphs[ROLE_FACE].outputs[0].shape[-1]))
        speculation = Speculation(self._store, options.focus_every,
                                  max_frames if options.frame_selection == "first" else None,
                                  refine=options.focus_refine)
        self._neutral: dict[str, np.ndarray] = {}  # registered neutral faces by person
        self._hints = HintBoard(options.hint_tolerance)
        self._worker = VisionWorker(self._ring, self._store, speculation, self._hints, self._neutral.get,
                                    WorkerOptions(options.vision_stride, options.stride_backlog,
                                                  options.encode_batch))
        policy = (ExpressionPolicy.from_file(options.policy_table, options.seed)
                  if options.policy_table else ExpressionPolicy(seed=options.seed))
        self._turns = TurnPath(bundle, context_turns=options.context_turns, prompt=options.prompt,
                               max_frames=max_frames, policy=policy)
        self._speculator = (TextSpeculator(self._turns, self._speculation_sessions, self._store.dim)
                            if options.speculate else None)
        self._tally = TurnTally()
        self._turn_lock = threading.Lock()  # serialises turns, reset, register_neutral
        self._turn_id = 0
        self._closed = False
        if options.warm_up:
            self._warm_up(encoder, max_frames)
        if options.worker:
            self._worker.start()
        if self._speculator is not None:
            self._speculator.start()
        log.info("engine ready: %s, max_frames=%d, text_tokens=%d (%s), worker=%s", self.bundle_version,
                 max_frames, self._turns.text_tokens, m.fusion.padding, options.worker)

    def _warm_up(self, encoder: Optional[FaceEncoder], max_frames: int) -> None:
        """(Start-up.) One run of each session the turns use, at its largest shapes."""
        t0 = time.perf_counter()
        emb = np.zeros((max_frames, self._store.dim), np.float32)
        if self._faces_into_fusion and encoder is not None:
            batch = np.zeros((min(self.options.encode_batch, max_frames), *self._pre.shape), np.float32)
            emb = encoder.encode(batch)[:1].repeat(max_frames, axis=0)
        self._turns.warm_up(emb)
        log.info("warm-up at %d tokens and %d face slots: %.0f ms", self._turns.text_tokens, max_frames,
                 (time.perf_counter() - t0) * 1e3)

    def _speculation_sessions(self) -> SpeculationSessions:
        """(Speculation thread, first partial.) A one-thread session of the text encoder; when faces
        do not reach the fusion, its text-only answer is speculated too, on the turn path's fusion."""
        b, opt = self._bundle, self.options
        so = SessionOptions(intra_op_threads=opt.speculate_threads, allow_spinning=opt.allow_spinning)
        text = TextEncoder(make_session(b.path / b.chosen[ROLE_TEXT].file, so), b.manifest.graphs[ROLE_TEXT],
                           b.manifest.text)
        return SpeculationSessions(text, None if self._faces_into_fusion else self._turns.fusion)

    @classmethod
    def from_bundle(cls, path: Union[str, Path], options: Optional[EngineOptions] = None) -> "Engine":
        """Open the bundle folder (hashes and graphs checked against its manifest) and start.
        The face encoder is not loaded when its faces would not reach the fusion (use_faces)."""
        options = options or EngineOptions()
        manifest = Manifest.load(Path(path))
        skip = () if faces_fused(options.use_faces, manifest) else (ROLE_FACE,)
        return cls(open_bundle(Path(path), options.bundle_options(), skip_roles=skip), options)

    @property
    def bundle_version(self) -> str:
        return self._bundle.version

    @property
    def manifest(self) -> Manifest:
        return self._bundle.manifest

    @property
    def loaded_graphs(self) -> list[str]:
        """The graph roles with a session (the face encoder is left out when it is not used)."""
        return list(self._bundle.sessions)

    @property
    def untrained_components(self) -> list[str]:
        return list(self._bundle.manifest.untrained_components)

    @property
    def int8_fallbacks(self) -> list[str]:
        """Graph roles whose int8 file failed its self-check on this CPU (their fp32 graph runs)."""
        return self._bundle.int8_fallbacks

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
        self._ring.push(data, timestamp, seq, fmt, width, height)

    def begin_utterance(self, start: float, person_id: Optional[str] = None) -> None:
        """A human utterance started at ``start`` (frame clock, s; the robot's VAD): the worker
        re-anchors its speculation there (against ``person_id``'s registered neutral face), so the
        turn ending this utterance reuses it. Raises TurnError for a bad start or person_id."""
        self._check_open()
        start = finite_seconds(start, "utterance start")
        if person_id is not None and (not isinstance(person_id, str) or not person_id):
            raise TurnError(f"person_id {person_id!r} must be a non-empty string")
        self._hints.post(UtteranceHint(start, person_id, explicit=True))

    def add_vision_listener(self, listener: VisionListener) -> None:
        """Call ``listener`` (on the worker thread; it must only store the value) with each processed
        frame's FrameVision: faces, active speaker, focus region."""
        self._worker.add_listener(listener)

    # --- turns ------------------------------------------------------------------------------
    def on_partial(self, text: str, speaker: Optional[str] = None) -> None:
        """An interim transcript of the utterance being spoken (streaming ASR): its prompt is
        encoded speculatively (newest wins); returns at once. Raises TurnError when invalid."""
        self._check_open()
        turn = self._turns.admit(text, speaker, False)
        if self._speculator is not None:
            self._speculator.submit(turn)
            if self._faces_into_fusion:
                self._worker.expect_turn()

    def on_turn(self, text: str, start: Optional[float], end: float, speaker: Optional[str] = None,
                from_robot: bool = False, duration: Optional[float] = None,
                person_id: Optional[str] = None) -> TurnResult:
        """Answer one dialogue turn (see the module docstring). Raises TurnError when invalid,
        EngineClosedError after close()."""
        t0 = time.perf_counter()
        self._check_open()
        try:
            turn = self._turns.admit(text, speaker, from_robot)
            start, end = turn_window(start, end, duration)
        except TurnError:
            self._tally.add(turn_errors=1)
            raise
        with self._turn_lock:
            self._turn_id += 1
            if turn.from_robot:
                return self._robot_turn(turn, self._turn_id, end, t0)
            match = self._hints.match(start, person_id)
            try:
                return self._human_turn(turn, self._turn_id, start, end, match, t0)
            except TurnError:  # e.g. the training prompt needs a speaker name the turn lacks
                self._tally.add(turn_errors=1)
                raise
            finally:
                if self._speculator is not None:  # speculation goes on, with the new context
                    self._speculator.release()

    def _robot_turn(self, turn: Turn, turn_id: int, end: float, t0: float) -> TurnResult:
        self._turns.context.add(turn)
        self._hints.end_turn(end)  # the person's reply starts after the robot's turn
        self._worker.request_stream_reset()
        self._tally.add(turns=1, robot_turns=1)
        return self._turns.result(turn_id, from_robot=True, notes=[Note(NoteCode.ROBOT_TURN)],
                                  timings=StageTimings(total_ms=(time.perf_counter() - t0) * 1e3))

    def _human_turn(self, turn: Turn, turn_id: int, start: float, end: float, match: HintMatch,
                    t0: float) -> TurnResult:
        timings = StageTimings()
        notes = match.notes(start, self._neutral)
        request = self._face_request(match)
        with self._worker.paused() as pause:  # the worker parks at once: the graphs get both cores
            text, probs = self._text_states(turn, notes, pause)
            timings.tokenize_ms, timings.text_encoder_ms = text.tokenize_ms, text.encode_ms
            early = None
            if not self._faces_into_fusion:  # text alone: answered before the vision lock
                early = self._turns.answer(text, np.zeros((0, self._store.dim), np.float32), probs)
            refs = self._ring.window(match.start, end)
            timings.vision_wait_ms, request = self._hold_vision(pause, request, refs)
            t = time.perf_counter()
            faces = turn_faces(self._store, self._worker.speculation, refs, request)
            self._worker.end_stream(end, now=pause.held)
            timings.vision_tail_ms = (time.perf_counter() - t) * 1e3
            fused = faces.embeddings if self._faces_into_fusion else faces.embeddings[:0]
            answer = early if early is not None else self._turns.answer(text, fused)
        timings.fusion_ms, timings.policy_ms = answer.fusion_ms, answer.policy_ms
        notes.extend(faces.notes)
        notes.extend(face_notes(faces, fused=self._faces_into_fusion, use_faces=self.options.use_faces,
                                encoder_trained=self.manifest.graphs[ROLE_FACE].trained))
        self._turns.context.add(turn)
        self._hints.count(match)
        self._tally.add(turns=1, frames_tail=faces.tail_frames, faces_encoded_tail=faces.tail_encoded,
                    faces_reused=faces.reused)
        timings.total_ms = (time.perf_counter() - t0) * 1e3
        result = self._turns.result(turn_id, from_robot=False, notes=notes, timings=timings, answer=answer,
                                    face_frames=len(fused), frames_in_window=faces.frames_in_window,
                                    frames_skipped=faces.frames_skipped, frames_failed=faces.frames_failed,
                                    faces_used=faces.used, window=(match.start, end))
        log.debug("turn %d: %s (%d faces, %.1f ms)", turn_id, answer.emotion, len(fused), timings.total_ms)
        return result

    def _text_states(self, turn: Turn, notes: list[Note], pause: Pause) -> tuple[TextStates, Optional[np.ndarray]]:
        """The turn's text states: the speculative encoding of its exact prompt (its ms: the wait
        for it) or the text encoder now; and the text-only probabilities when speculated too."""
        prompt = self._turns.prompt(turn)
        done, waited_ms = self._speculator.claim(prompt) if self._speculator is not None else (None, 0.0)
        if done is None:
            if self._faces_into_fusion:  # the worker encodes the queued faces beside the text encoder
                pause.encode_queued()
            text = self._turns.encode(prompt)
            if self._speculator is None:
                return text, None
            self._speculator.note_cold(text.encode_ms)
            return text, None
        notes.append(Note(NoteCode.SPECULATIVE_TEXT))
        return dataclasses.replace(done.states, tokenize_ms=prompt.tokenize_ms, encode_ms=waited_ms), \
            done.probabilities

    def _hold_vision(self, pause: Pause, request: TurnFaceRequest, refs: list) -> tuple[float, TurnFaceRequest]:
        """Take the frame store for the turn's faces; returns the ms waited and the request.

        A turn that only reads the store does not wait for a parked frame to finish. Nor does a
        bounded turn whose window already holds speaker crops (its tail would skip the frames the
        worker has not reached): it reads and encodes with the worker parked in its detector, and
        the frame in flight, left out of this turn, is finished after it."""
        if not request.process_tail:
            return pause.quiesce(), request
        if request.tail_limit_with_faces != 0:
            return pause.wait(), request
        waited = pause.quiesce(encoder=True)
        if pause.held:
            return waited, request
        if any(self._store.has_any_crop(r) for r in refs):
            return waited, dataclasses.replace(request, process_tail=False)
        return waited + pause.wait(), request

    def _face_request(self, match: HintMatch) -> TurnFaceRequest:
        opt = self.options
        bounded = opt.bounded_tail
        return TurnFaceRequest(
            max_frames=self._turns.max_frames, selection=opt.frame_selection,
            neutral=self._neutral.get(match.person_id) if match.person_id is not None else None,
            neutral_id=match.person_id, neutral_anchor=opt.neutral_anchor,
            tail_limit=opt.tail_max_frames if bounded else None,
            tail_limit_with_faces=opt.tail_max_frames_with_faces if bounded else None,
            face_limit=opt.tail_max_faces if bounded else None,
            process_tail=self._faces_into_fusion or not bounded, encode_threads=opt.turn_threads)

    # --- neutral faces, reset, stats, close ---------------------------------------------------
    def register_neutral(self, person_id: str, image: Buffer, fmt: str = "jpeg",
                         width: Optional[int] = None, height: Optional[int] = None) -> None:
        """Register ``person_id``'s neutral face from one image (the centred confident face).

        Raises FrameDecodeError for undecodable data and NeutralFaceError when no face qualifies.
        """
        self._check_open()
        if not isinstance(person_id, str) or not person_id:
            raise ValueError("person_id must be a non-empty string")
        frame = decode_frame(image, fmt, width, height, self.options.max_frame_pixels)
        with self._turn_lock:
            with self._worker.paused() as pause:
                pause.wait()
                try:
                    self._neutral[person_id] = self._store.neutral_face(frame)
                except NeutralFaceError as exc:
                    raise NeutralFaceError(f"{person_id!r}: {exc}") from exc
        log.info("registered neutral face for %r", person_id)

    def reset(self) -> None:
        """Start a new dialogue: forget the context (buffered frames are kept)."""
        self._check_open()
        with self._turn_lock:
            self._turns.context.reset()
            self._worker.request_stream_reset()
        log.info("dialogue reset")

    def stats(self) -> EngineStats:
        """A snapshot of every stage's counters (plain ints: the worker need not stop)."""
        partials = self._speculator.counters() if self._speculator is not None else PartialCounters()
        return EngineStats.merge(self._ring, self._store.counters, self._worker.speculation.counters,
                                 self._tally.snapshot(), self._hints,
                                 self._worker.running, self.manifest.untrained_components, partials,
                                 frames_parked=self._worker.parks,
                                 graph_precision={r: g.precision for r, g in self._bundle.chosen.items()},
                                 int8_fallbacks=self._bundle.int8_fallbacks)

    def wait_idle(self, timeout: float = 10.0) -> bool:
        """Block until the worker has processed every frame pushed so far and every partial given
        is encoded or superseded (tests, offline runs)."""
        t0 = time.monotonic()
        ok = self._worker.wait_idle(timeout)
        if self._speculator is not None:
            ok = self._speculator.wait_idle(max(0.0, timeout - (time.monotonic() - t0))) and ok
        return ok

    def close(self) -> None:
        """Stop the worker thread and release the sessions (call it, or use ``with``)."""
        if self._closed:
            return
        self._closed = True
        if self._speculator is not None:
            self._speculator.stop()
        self._worker.stop()
        self._store.close()
        self._bundle.sessions.clear()

    def __enter__(self) -> "Engine":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

