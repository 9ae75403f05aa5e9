"""The Engine: frames and dialogue turns in, one emotion and one robot expression per human turn out.

Usage::

    with Engine.from_bundle("bundle/") as engine:
        engine.push_frame(jpeg_bytes, timestamp=t, seq=n)           # frame receiver thread
        result = engine.on_turn("I got the job!", start=t0, end=t1) # turn thread
        result.emotion, result.probabilities, result.expression, result.timings

Times are seconds on the clock the robot stamps its frames and turns with.

Threads. ``push_frame`` (one thread) only copies the bytes into the preallocated ring buffer and
never waits for inference. A vision worker thread processes new frames as they arrive (decode ->
MTCNN -> running speaker track -> crop -> speculative face encoding, batched; see ``vision.py``).
``on_turn`` / ``reset`` (another thread; turns are serialised) have priority: a turn first raises
a flag the worker checks between frames and runs the tokenizer and text encoder while the worker
finishes the frame in flight; then it takes the vision lock (``vision_wait_ms``: what is left of
that wait), processes the window's frames the worker has not reached and encodes the faces whose
speculative embeddings it cannot reuse (``vision_tail_ms``), and runs fusion and policy with the
worker paused. With ``worker=False`` all vision work happens at the end of the turn (tests,
ablation); the result is the same as with the worker when nothing is strided. Under load (more
than ``stride_backlog`` frames waiting) the worker strides frames, and at a turn's end at most
``tail_max_frames`` unprocessed frames are processed (``tail_max_frames_with_faces``, default 0,
when the frames already processed hold a speaker face); strided frames are counted and not used.

Neutral faces and the speech-start hint. The neutral face is the first face of the turn's own
frames (as in training), so an embedding depends on which face is the utterance's first. ASR
reports a turn only at its end; by default the worker encodes speculatively against the first
speaker face it saw after the previous turn, which is right when the person starts speaking at
once. ``begin_utterance(start)`` (the robot's VAD knows when speech began; the native protocol's
``utterance_start``) re-anchors the speculation on the first speaker face at/after ``start``; a
turn whose start is within ``hint_tolerance`` of it is taken to start there, so every streamed
embedding is reused and the result equals the no-worker path for the same frames. Every turn's
end is an implicit hint too (a follow-on utterance usually starts as the previous turn ends): the
worker anchors on the first face stamped at/after it, and a turn starting within
``hint_tolerance`` of it is taken to start there (``follow_on_turns``; a note says so). Without a hint,
a turn that began later than the worker's anchor needs its faces encoded again at its end: then at
most ``tail_max_faces`` of those faces, spread uniformly over the turn (first face kept as the
neutral), are encoded and used, the rest counted in ``frames_skipped``, with a note.
``neutral_anchor="segment"`` instead takes the worker's anchor as the neutral face (differs from
training).

Counting per turn: ``frames_skipped`` = strided frames + faces left out (beyond ``max_frames``,
over ``tail_max_faces``); ``frames_failed`` = frames that could not be used (corrupt JPEG,
overwritten in the ring before being processed, face box outside the frame).

A turn's frames are those with ``start <= timestamp <= end`` (``start = end - duration`` when
start is None), whatever order they arrived in (frames are kept sorted by timestamp; late frames
are counted in ``out_of_order_frames``). No face in them: the turn is answered from text alone
(face mask all zero), ``used_faces=False`` and a note; never black images. Robot turns
(``from_robot=True``) join the dialogue context and are answered at once without inference.

Bad input never breaks the engine: a refused frame raises FrameDecodeError from ``push_frame``
(oversized, unknown format, raw size mismatch; counted), a corrupt JPEG is found by the worker and
counted (``decode_errors``), an invalid turn raises TurnError (counted) and changes nothing;
buffered frames and the context are kept.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import numbers
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Union

import numpy as np

from .active_speaker import TrackOptions, choose_active
from .bundle import Bundle, BundleOptions, open_bundle
from .errors import TurnError, UGotMeError
from .face_encoder import FaceEncoder
from .face_preprocess import FacePreprocessor, NeutralNormaliser
from .fusion import Fusion, pad_faces, softmax
from .jpeg import decode_frame
from .manifest import (LABELS, ROLE_FACE, ROLE_FUSION, ROLE_ONET, ROLE_PNET, ROLE_RNET,
                       ROLE_TEXT, Manifest)
from .mtcnn import DetectorOptions, FaceDetector
from .policy import ExpressionPolicy
from .results import StageTimings, TurnResult
from .ring_buffer import DEFAULT_CAPACITY, DEFAULT_MAX_FRAME_BYTES, FrameRing
from .sessions import SessionOptions
from .text import DialogueContext, Tokenizer, Turn, build_input_ids, pad_batch
from .text_encoder import TextEncoder
from .vision import FRAME_SELECTIONS, VisionCache

log = logging.getLogger(__name__)

Buffer = Union[bytes, bytearray, memoryview, np.ndarray]
VISION_ROLES = (ROLE_PNET, ROLE_RNET, ROLE_ONET, ROLE_FACE)
TURN_ROLES = (ROLE_TEXT, ROLE_FUSION)

__all__ = ["Engine", "EngineClosedError", "EngineOptions", "EngineStats", "NeutralFaceError"]


class NeutralFaceError(UGotMeError, ValueError):
    """A neutral face image to register holds no usable face."""


class EngineClosedError(UGotMeError, RuntimeError):
    """The Engine was used after close()."""


@dataclass(frozen=True)
class EngineOptions:
    """How the Engine runs a bundle.

    precision: "auto" (int8 where the bundle kept it) | "fp32" | "int8".
    turn_threads / vision_threads: intra-op threads of the turn path's sessions (text encoder,
      fusion) and of the vision sessions (MTCNN, face encoder). Defaults for 2 cores: the turn
      path runs while the worker is paused, so it takes both cores; the worker runs alongside the
      frame receiver and the server, so it takes one. Spinning is off (it doubled MTCNN time here
      when sessions share cores).
    detect_max_side: MTCNN runs on a copy shrunk to this longer side (crops come from the full
      frame); None: full resolution. 640 keeps 40-px faces in 720p frames (mtcnn.py).
    frame_selection: "first" (the first max_frames face frames, as in training) | "uniform".
    max_frames / context_turns: None = the manifest's values.
    vision_stride: "auto" (stride when more than stride_backlog frames wait) | "off".
    tail_max_frames: with the worker on and vision_stride "auto", at most this many of a turn's
      frames the worker has not reached are processed at the turn's end (spread uniformly, the
      rest counted as strided): bounds the turn latency when the worker lags.
    tail_max_frames_with_faces: the same bound when the frames the worker did process already
      hold a speaker face (default 0: the turn is answered with its streamed faces and the last
      frames the worker had not reached are counted as strided; decoding, detecting and encoding
      them at the end took about 70-200 ms a 720p frame on this 2-core host at load 5-8, and
      with "first" frame selection they are the least needed). tail_max_frames then only applies to a turn with no streamed face.
    tail_max_faces: with the worker on and vision_stride "auto", when more than this many of the
      turn's selected faces have no reusable speculative embedding (the turn began later than the
      face the worker anchored on and no begin_utterance hint said so, or the worker lagged),
      only a uniform subset of this many of those faces is encoded and used (frame_selection is
      applied first; the first face, the neutral, always stays; faces already encoded stay too),
      the rest counted in frames_skipped and a note added. Sized for the tail: the int8
      default-bundle face encoder (one thread, as the vision sessions run) took 31-43 ms a face in
      batches of 4 on this host at load 6.6 on 2 cores, an estimated 12-15 ms idle, so 4 faces
      keep the encoding near 60 ms. None: no limit. vision_stride "off" lifts both tail bounds
      (exact processing, tests).
    hint_tolerance: seconds; a turn whose start lies within this of the latest begin_utterance
      hint is taken to start at the hint (one frame period at 25 FPS by default), so the worker's
      speculative encodings, anchored on the hint, are reused.
    worker: False runs all vision work at the end of each turn.
    warm_up: run the text encoder and fusion once at their largest shapes (the bundle's token
      limit, max_frames face slots) and the face encoder at its batch size before the worker
      starts: onnxruntime sizes its memory arenas now, so the first turn is not slower than the
      others and the resident size does not creep up later as longer prompts arrive.
    focus_every: the worker's focus detection (vision.py): while it tracks the speaker, MTCNN
      runs only in a region three face widths wide around the speaker's box, and on the whole
      frame every focus_every-th processed frame (and whenever no speaker is tracked), so a new
      face is seen within that many frames. Measured on this 2-core host (`ugotme bench`, one
      thread, 1280x720 scene with three faces, fp32 face encoder): the worker's work per frame
      fell from 116-118 ms (whole frames) to 58-71 ms. 0 or 1: every frame is detected whole.
      Turn-end and no-worker processing always detect whole frames, so with focus on the
      worker's face boxes can differ from the no-worker path's by the detection scale (tests
      that compare the two set it to 0).
    use_faces: "auto" (default) feeds the turn's face embeddings to the fusion only when the
      bundle's face encoder is trained: an untrained (random) encoder carries no information and
      a fusion head trained on transcripts alone never saw faces, so its answers would only get
      worse; faces are still detected and counted, and every such reply says so in its notes.
      "always" feeds them regardless (latency work with untrained bundles); "never" answers every
      turn from text alone.
    neutral_anchor: "window" (default, as in training): the neutral face is the first face of the
      turn's own frames; the worker's speculative encodings are reused only when that face is the
      first one it saw after the previous turn, otherwise the turn's faces are encoded at its end
      (measured with the default bundle, int8, on this loaded 2-core host: a 25-face turn after
      a gap took 1.2 s of tail encoding, against 2 ms with "segment"). "segment": the speaker's first face since the
      previous turn ended (their listening face just before speaking) when it overlaps the turn's
      first face; every face is then encoded while it streams in. Differs from training in which
      frame is the neutral one; the no-worker path has no such face and acts as "window".
    """

    precision: str = "auto"
    verify_hashes: bool = True
    turn_threads: int = 2
    vision_threads: int = 1
    allow_spinning: bool = False
    ring_capacity: int = DEFAULT_CAPACITY
    max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES
    detect_max_side: Optional[int] = 640
    frame_selection: str = "first"
    max_frames: Optional[int] = None
    context_turns: Optional[int] = None
    policy_table: Optional[Path] = None
    seed: Optional[int] = None
    vision_stride: str = "auto"
    stride_backlog: int = 8
    tail_max_frames: int = 4
    tail_max_frames_with_faces: int = 0
    tail_max_faces: Optional[int] = 4
    hint_tolerance: float = 0.04
    neutral_anchor: str = "window"
    encode_batch: int = 4
    worker: bool = True
    focus_every: int = 5
    warm_up: bool = True
    track_iou: float = 0.3
    track_max_lost: int = 12
    prompt: str = "deployment"  # "deployment" (no speaker names) | "training" (speaker names, as the paper evaluates)
    use_faces: str = "auto"

    def __post_init__(self) -> None:
        if self.neutral_anchor not in ("window", "segment"):
            raise ValueError(f"neutral_anchor {self.neutral_anchor!r} not in ('window', 'segment')")
        if self.frame_selection not in FRAME_SELECTIONS:
            raise ValueError(f"frame_selection {self.frame_selection!r} not in {FRAME_SELECTIONS}")
        if self.vision_stride not in ("auto", "off"):
            raise ValueError(f"vision_stride {self.vision_stride!r} not in ('auto', 'off')")
        if self.max_frames is not None and self.max_frames < 1:
            raise ValueError(f"max_frames must be >= 1, got {self.max_frames}")
        if isinstance(self.focus_every, bool) or not isinstance(self.focus_every, int) or self.focus_every < 0:
            raise ValueError(f"focus_every must be an int >= 0, got {self.focus_every!r}")
        if self.stride_backlog < 1 or self.encode_batch < 1 or self.tail_max_frames < 0:
            raise ValueError("stride_backlog and encode_batch must be >= 1, tail_max_frames >= 0")
        if self.tail_max_frames_with_faces < 0:
            raise ValueError(f"tail_max_frames_with_faces must be >= 0, "
                             f"got {self.tail_max_frames_with_faces}")
        if self.tail_max_faces is not None and self.tail_max_faces < 1:
            raise ValueError(f"tail_max_faces must be >= 1 or None, got {self.tail_max_faces}")
        if not (math.isfinite(self.hint_tolerance) and self.hint_tolerance >= 0):
            raise ValueError(f"hint_tolerance must be a finite number >= 0, got {self.hint_tolerance}")
        if self.prompt not in ("deployment", "training"):
            raise ValueError(f"prompt {self.prompt!r} not in ('deployment', 'training')")
        if self.use_faces not in ("auto", "always", "never"):
            raise ValueError(f"use_faces {self.use_faces!r} not in ('auto', 'always', 'never')")

    def bundle_options(self) -> BundleOptions:
        vision = SessionOptions(intra_op_threads=self.vision_threads, allow_spinning=self.allow_spinning)
        turn = SessionOptions(intra_op_threads=self.turn_threads, allow_spinning=self.allow_spinning)
        sessions = {r: vision for r in VISION_ROLES} | {r: turn for r in TURN_ROLES}
        return BundleOptions(precision=self.precision, sessions=sessions, verify_hashes=self.verify_hashes)


@dataclass
class EngineStats:
    """Counters since start-up (a snapshot)."""

    frames_received: int = 0
    frames_refused: int = 0  # push_frame raised FrameDecodeError (oversized, bad raw size, format)
    frames_decoded: int = 0
    decode_errors: int = 0  # corrupt or truncated JPEG found by the worker / tail
    frames_dropped: int = 0  # overwritten in the ring before they were processed
    frames_strided: int = 0  # skipped by the worker under load
    frames_focused: int = 0  # detected by the worker in the speaker's region only (focus_every)
    out_of_order_frames: int = 0
    faces_found: int = 0  # processed frames with a confident face
    turns: int = 0  # answered turns, human and robot
    robot_turns: int = 0
    turn_errors: int = 0  # turns refused with TurnError
    frames_tail: int = 0  # frames processed at the end of a turn rather than streamed
    faces_encoded_stream: int = 0  # faces the worker encoded while streaming (speculatively)
    faces_encoded_tail: int = 0
    faces_reused: int = 0  # speculative worker encodings reused by a turn
    utterance_hints: int = 0  # begin_utterance calls
    hints_used: int = 0  # human turns whose start matched the latest hint
    follow_on_turns: int = 0  # human turns whose start matched the previous turn's end
    worker_running: bool = False
    untrained_components: list[str] = field(default_factory=list)


def faces_fused(use_faces: str, manifest: Manifest) -> bool:
    """Whether a turn's face embeddings go into the fusion (EngineOptions.use_faces)."""
    return use_faces == "always" or (use_faces == "auto" and manifest.graphs[ROLE_FACE].trained)


class Engine:
    """One bundle's sessions, the frame ring, the vision worker and the dialogue context."""

    def __init__(self, bundle: Bundle, options: Optional[EngineOptions] = None) -> None:
        self.options = options = options or EngineOptions()
        self._bundle = bundle
        m = bundle.manifest
        self._tokenizer = Tokenizer.from_bundle(bundle.path, m.text)
        self._text = TextEncoder(bundle.sessions[ROLE_TEXT], m.graphs[ROLE_TEXT])
        self._fusion = Fusion(bundle.sessions[ROLE_FUSION], m.graphs[ROLE_FUSION], m.fusion)
        self._pre = FacePreprocessor(m.face)
        encoder = (FaceEncoder(bundle.sessions[ROLE_FACE], m.graphs[ROLE_FACE], max_batch=options.encode_batch)
                   if ROLE_FACE in bundle.sessions else None)
        detector = FaceDetector.from_bundle(bundle, DetectorOptions(detect_max_side=options.detect_max_side))
        self._track_options = TrackOptions.from_config(m.face, iou_threshold=options.track_iou,
                                                       max_lost_frames=options.track_max_lost)
        self._ring = FrameRing(options.ring_capacity, options.max_frame_bytes)
        self._faces_into_fusion = faces_fused(options.use_faces, m)
        if self._faces_into_fusion and encoder is None:
            raise UGotMeError(f"use_faces={options.use_faces!r} needs the face encoder, but the bundle "
                              "was opened without it")
        if options.use_faces == "auto" and not self._faces_into_fusion:
            log.warning("face encoder untrained: faces are detected but turns are answered from text "
                        "alone; the face encoder is not %s (use_faces='always' overrides)",
                        "loaded" if encoder is None else "run")
        # Faces that the fusion will not see are detected and counted but never encoded.
        self._max_frames = min(options.max_frames or m.face.max_frames, m.fusion.max_frames)
        self._vision = VisionCache(self._ring, detector, self._pre, encoder, self._track_options,
                                   NeutralNormaliser(m.face), focus_every=options.focus_every,
                                   encode=self._faces_into_fusion,
                                   speculate_limit=self._max_frames if options.frame_selection == "first" else None,
                                   face_dim=int(m.graphs[ROLE_FACE].outputs[0].shape[-1]))
        self._detector = detector
        context_turns = options.context_turns if options.context_turns is not None else m.text.context_turns
        self._text_cfg = dataclasses.replace(m.text, context_turns=context_turns)
        self._context = DialogueContext(context_turns)
        self._policy = (ExpressionPolicy.from_file(options.policy_table, options.seed)
                        if options.policy_table else ExpressionPolicy(seed=options.seed))
        self._neutral: dict[str, np.ndarray] = {}
        self._text_tokens = min(m.text.max_tokens, m.fusion.text_tokens)
        self._stats = EngineStats(untrained_components=list(m.untrained_components))
        self._stats_lock = threading.Lock()
        self._vision_lock = threading.Lock()  # held by whoever uses the VisionCache / detector
        self._turn_lock = threading.Lock()  # serialises turns, reset, register_neutral
        self._no_turn = threading.Event()  # cleared while a turn (or registration) needs the cores
        self._no_turn.set()
        self._stream_reset = threading.Event()  # a turn ended: restart the worker's speculation
        self._hint_lock = threading.Lock()  # guards _hint only (never held during inference)
        # latest utterance start, its person, and whether begin_utterance gave it (False: the
        # previous turn's end, the implicit start of a follow-on utterance)
        self._hint: Optional[tuple[float, Optional[str], bool]] = None
        self._hint_dirty = threading.Event()  # the worker has to (re)apply _hint
        self._stop = threading.Event()
        self._next = 0  # next ring index for the worker
        self._turn_id = 0
        self._closed = False
        self._worker: Optional[threading.Thread] = None
        if options.warm_up:
            self._warm_up(encoder)
        if options.worker:
            self._worker = threading.Thread(target=self._worker_loop, name="ugotme-vision", daemon=True)
            self._worker.start()
        log.info("engine ready: %s, max_frames=%d, text_tokens=%d (%s), worker=%s", self.bundle_version,
                 self._max_frames, self._text_tokens, m.fusion.padding, options.worker)

    def _warm_up(self, encoder: Optional[FaceEncoder]) -> None:
        """(Start-up.) One run of each session the turns use, at its largest shapes."""
        t0 = time.perf_counter()
        m = self.manifest
        ids = np.full((1, self._text_tokens), m.text.pad_id, np.int64)
        ids[0, 0], ids[0, -1] = m.text.bos_id, m.text.eos_id
        mask = np.ones_like(ids)
        states = self._text.encode(ids, mask)
        emb = np.zeros((self._max_frames, self._vision.dim), np.float32)
        if self._faces_into_fusion and encoder is not None:
            emb = encoder.encode(np.zeros((min(self.options.encode_batch, self._max_frames), *self._pre.shape),
                                          np.float32))[:1].repeat(self._max_frames, axis=0)
        face_emb, face_mask = pad_faces(emb, m.fusion)
        self._fusion.logits(states, mask, face_emb, face_mask)
        log.info("warm-up at %d tokens and %d face slots: %.0f ms", self._text_tokens, face_emb.shape[1],
                 (time.perf_counter() - t0) * 1e3)

    @classmethod
    def from_bundle(cls, path: Union[str, Path], options: Optional[EngineOptions] = None) -> "Engine":
        """Open the bundle folder (hashes and graphs checked against its manifest) and start.
        The face encoder is not loaded when its faces would not reach the fusion (use_faces)."""
        options = options or EngineOptions()
        manifest = Manifest.load(Path(path))
        skip = () if faces_fused(options.use_faces, manifest) else (ROLE_FACE,)
        return cls(open_bundle(Path(path), options.bundle_options(), skip_roles=skip), options)

    # --- properties ---------------------------------------------------------------------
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

    # --- frames -------------------------------------------------------------------------
    def push_frame(self, data: Buffer, timestamp: float, seq: int, fmt: str = "jpeg",
                   width: Optional[int] = None, height: Optional[int] = None) -> None:
        """Store one frame (copied once into the ring; never waits for inference).

        data: JPEG bytes or raw bgr8/rgb8 pixels (width*height*3 bytes), any bytes-like object;
        timestamp: acquisition time (s). Raises FrameDecodeError (counted) when refused,
        EngineClosedError after close().
        """
        self._check_open()
        try:
            self._ring.push(data, timestamp, seq, fmt, width, height)
        finally:
            with self._stats_lock:
                self._stats.frames_received += 1

    # --- the worker ---------------------------------------------------------------------
    def _worker_loop(self) -> None:
        """Process new frames one at a time, re-reading the backlog after each so the stride adapts.

        Backlog <= stride_backlog (or vision_stride "off"): the oldest waiting frame is processed.
        Larger: stride = backlog // stride_backlog + 1; the next stride - 1 frames are marked
        strided (counted, never used) and the one after them is processed, so the worker keeps up
        with the camera at a reduced frame rate instead of falling ever further behind.
        """
        opt = self.options
        while not self._stop.is_set():
            if not self._no_turn.is_set():
                self._no_turn.wait(0.1)
                continue
            refs, lost = self._ring.refs_since(self._next)
            with self._vision_lock:
                if self._stream_reset.is_set():
                    self._stream_reset.clear()
                    self._vision.reset_stream()
                    self._hint_dirty.set()  # a pending hint for the next utterance survives
                if self._hint_dirty.is_set():
                    self._hint_dirty.clear()
                    self._apply_hint()
                if lost:
                    self._vision.counters.frames_dropped += lost
                if not self._no_turn.is_set():
                    continue
                todo = [r for r in refs if not self._vision.has(r)]  # the tail may have done some
                if refs and not todo:
                    self._next = refs[-1].index + 1
                if not todo:
                    if self._vision.pending:
                        self._safe(self._vision.flush_speculative)
                        continue
                else:
                    stride = 1
                    if opt.vision_stride == "auto" and len(todo) > opt.stride_backlog:
                        stride = len(todo) // opt.stride_backlog + 1
                    for ref in todo[:stride - 1]:
                        self._vision.mark_strided(ref)
                    ref = todo[stride - 1]
                    self._safe(self._vision.process, ref, True)
                    self._next = ref.index + 1
                    if self._vision.pending >= opt.encode_batch:
                        self._safe(self._vision.flush_speculative, opt.encode_batch)
                    continue
            self._ring.wait_for_push(self._next, timeout=0.1)

    def _apply_hint(self) -> None:
        """(Worker, vision lock held.) Re-anchor the speculation on the latest hint, if any."""
        with self._hint_lock:
            hint = self._hint
        if hint is None:
            return
        start, person_id, _ = hint
        neutral = self._neutral.get(person_id) if person_id is not None else None
        self._safe(self._vision.begin_segment, start, neutral, person_id)

    @staticmethod
    def _safe(fn, *args) -> None:
        try:
            fn(*args)
        except Exception:  # noqa: BLE001 - one bad frame must not stop the worker
            log.exception("vision worker: %s failed", getattr(fn, "__name__", fn))

    def _pause_worker(self) -> float:
        """Raise the turn flag and take the vision lock; returns ms waited for the worker."""
        t0 = time.perf_counter()
        self._no_turn.clear()
        self._vision_lock.acquire()
        return (time.perf_counter() - t0) * 1e3

    def _resume_worker(self) -> None:
        self._vision_lock.release()
        self._no_turn.set()

    # --- turns --------------------------------------------------------------------------
    def begin_utterance(self, start: float, person_id: Optional[str] = None) -> None:
        """A human utterance started at ``start`` (frame clock, seconds; from the robot's VAD/ASR).

        Cheap and thread-safe: it records the hint and returns; the worker applies it before its
        next frame, re-anchoring its speculative face encodings on the first speaker face
        at/after ``start`` (against ``person_id``'s registered neutral face when there is one),
        so the turn that ends this utterance (its start within ``hint_tolerance`` of ``start``)
        reuses them and only the frames not yet processed remain for its end. The turn's result
        is the same as without the worker for the same frames. A later hint replaces an earlier
        one; a human turn ending at/after ``start`` uses it up. Raises TurnError for a start that
        is not a finite number, EngineClosedError after close().
        """
        self._check_open()
        if isinstance(start, bool) or not isinstance(start, numbers.Real) or not math.isfinite(start):
            raise TurnError(f"utterance start {start!r} is not a finite number of seconds")
        if person_id is not None and (not isinstance(person_id, str) or not person_id):
            raise TurnError(f"person_id {person_id!r} must be a non-empty string")
        with self._hint_lock:
            self._hint = (float(start), person_id, True)
        self._hint_dirty.set()
        with self._stats_lock:
            self._stats.utterance_hints += 1

    def _take_hint(self, start: float, person_id: Optional[str]
                   ) -> tuple[float, Optional[str], Optional[tuple[float, Optional[str], bool]]]:
        """The turn's start snapped to a matching hint (and the hint's person when the turn names
        none), and the hint that matched (None: none did)."""
        with self._hint_lock:
            hint = self._hint
        if hint is None or abs(start - hint[0]) > self.options.hint_tolerance:
            return start, person_id, None
        return hint[0], person_id if person_id is not None else hint[1], hint

    def _consume_hint(self, end: float) -> None:
        """After any turn: a hint at/before its end belonged to it (or is stale) and the turn's
        end becomes the implicit hint, the start of a follow-on utterance (in a conversation the
        next person usually speaks right after): the worker anchors its speculation on the first
        speaker face stamped at/after ``end``, and a turn starting within ``hint_tolerance`` of
        it reuses those encodings. A later hint is for the next utterance and is kept; either is
        applied again after the stream reset."""
        with self._hint_lock:
            if self._hint is None or self._hint[0] <= end:
                self._hint = (end, None, False)
        self._hint_dirty.set()

    def _check_open(self) -> None:
        if self._closed:
            raise EngineClosedError("the Engine is closed")

    def on_turn(self, text: str, start: Optional[float], end: float, speaker: Optional[str] = None,
                from_robot: bool = False, duration: Optional[float] = None,
                person_id: Optional[str] = None) -> TurnResult:
        """Answer one dialogue turn (see the module docstring). Raises TurnError when invalid,
        EngineClosedError after close()."""
        t0 = time.perf_counter()
        self._check_open()
        try:
            turn = Turn(text, speaker, bool(from_robot))
            start, end = self._window(start, end, duration)
        except TurnError:
            with self._stats_lock:
                self._stats.turn_errors += 1
            raise
        with self._turn_lock:
            self._turn_id += 1
            turn_id = self._turn_id
            if turn.from_robot:
                return self._robot_turn(turn, turn_id, end, t0)
            turn_start = start
            start, person_id, hint = self._take_hint(start, person_id)
            try:
                return self._human_turn(turn, turn_id, start, end, person_id, t0, hint, turn_start)
            except TurnError:  # e.g. the training prompt needs a speaker name the turn lacks
                with self._stats_lock:
                    self._stats.turn_errors += 1
                raise

    @staticmethod
    def _window(start: Optional[float], end: float, duration: Optional[float]) -> tuple[float, float]:
        def number(v: object, what: str) -> float:
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
                raise TurnError(f"turn {what} {v!r} is not a finite number of seconds")
            return float(v)
        end = number(end, "end")
        if start is None:
            if duration is None:
                raise TurnError("a turn needs start or duration")
            d = number(duration, "duration")
            if d < 0:
                raise TurnError(f"turn duration {d} is negative")
            start = end - d
        start = number(start, "start")
        if start > end:
            raise TurnError(f"turn start {start} is after its end {end}")
        return start, end

    def _result(self, turn_id: int, from_robot: bool) -> TurnResult:
        return TurnResult(turn_id=turn_id, emotion=None, probabilities={}, expression=None,
                          used_faces=False, face_frames=0, frames_in_window=0, frames_skipped=0,
                          from_robot=from_robot, bundle_version=self.bundle_version,
                          untrained_components=self.untrained_components)

    def _robot_turn(self, turn: Turn, turn_id: int, end: float, t0: float) -> TurnResult:
        self._context.add(turn)
        self._consume_hint(end)  # the person's reply starts after the robot's turn
        self._stream_reset.set()  # applied by the worker before its next frame: no waiting here
        with self._stats_lock:
            self._stats.turns += 1
            self._stats.robot_turns += 1
        result = self._result(turn_id, True)
        result.notes.append("robot turn: added to the dialogue context, no inference")
        result.timings.total_ms = (time.perf_counter() - t0) * 1e3
        return result

    def _human_turn(self, turn: Turn, turn_id: int, start: float, end: float,
                    person_id: Optional[str], t0: float,
                    hint: Optional[tuple[float, Optional[str], bool]] = None,
                    turn_start: Optional[float] = None) -> TurnResult:
        timings = StageTimings()
        notes: list[str] = []
        hinted = hint is not None and hint[2]
        follow_on = hint is not None and not hint[2]
        if hint is not None and turn_start is not None and turn_start != start:
            notes.append(f"turn start moved {(turn_start - start) * 1e3:+.0f} ms to "
                         f"{'the utterance hint' if hinted else 'the previous turn end'} (hint_tolerance)")
        neutral = self._neutral.get(person_id) if person_id is not None else None
        if person_id is not None and neutral is None:
            notes.append(f"person {person_id!r} has no registered neutral face: first face used")
        # The worker is told to stop first; the text path runs while it finishes its frame in
        # flight, then the vision tail and the fusion run with the worker paused.
        self._no_turn.clear()
        try:
            states, text_mask = self._text_states(turn, timings)
            timings.vision_wait_ms = self._pause_worker()
            try:
                t = time.perf_counter()
                refs = self._ring.window(start, end)
                bounded = self.options.worker and self.options.vision_stride == "auto"
                faces = self._vision.turn_faces(refs, self._max_frames, self.options.frame_selection,
                                                neutral, person_id,
                                                tail_limit=self.options.tail_max_frames if bounded else None,
                                                neutral_anchor=self.options.neutral_anchor,
                                                face_limit=self.options.tail_max_faces if bounded else None,
                                                tail_limit_with_faces=(self.options.tail_max_frames_with_faces
                                                                       if bounded else None))
                self._stream_reset.clear()
                self._vision.reset_stream()
                self._consume_hint(end)
                timings.vision_tail_ms = (time.perf_counter() - t) * 1e3
                fused = faces.embeddings if self._faces_into_fusion else faces.embeddings[:0]
                probs = self._fuse(states, text_mask, fused, timings)
            finally:
                self._vision_lock.release()
        finally:
            self._no_turn.set()
        notes.extend(faces.notes)
        if not refs:
            notes.append("no frames in the turn's time window: answered from text alone")
        elif faces.faces == 0:
            notes.append("no speaker face in the turn's frames: answered from text alone")
        elif not self._faces_into_fusion:
            notes.append(f"{faces.faces} speaker faces found but not used "
                         f"(use_faces={self.options.use_faces!r}, face encoder "
                         f"{'trained' if self.manifest.graphs[ROLE_FACE].trained else 'untrained'}): "
                         "answered from text alone")

        t = time.perf_counter()
        emotion = LABELS[int(np.argmax(probs))]
        expression = self._policy.choose(emotion)
        timings.policy_ms = (time.perf_counter() - t) * 1e3
        self._context.add(turn)

        with self._stats_lock:
            s = self._stats
            s.turns += 1
            s.frames_tail += faces.tail_frames
            s.faces_encoded_tail += faces.tail_encoded
            s.faces_reused += faces.reused
            s.hints_used += int(hinted)
            s.follow_on_turns += int(follow_on)
        result = self._result(turn_id, False)
        result.emotion = emotion
        result.probabilities = {lab: float(p) for lab, p in zip(LABELS, probs)}
        result.expression = expression
        result.used_faces = len(fused) > 0
        result.face_frames = len(fused)
        result.frames_in_window = faces.frames_in_window
        result.frames_skipped = faces.frames_skipped
        result.frames_failed = faces.frames_failed
        result.notes = notes
        timings.total_ms = (time.perf_counter() - t0) * 1e3
        result.timings = timings
        log.debug("turn %d: %s (%d faces, %.1f ms)", turn_id, emotion, result.face_frames, timings.total_ms)
        return result

    def _text_states(self, turn: Turn, timings: StageTimings) -> tuple[np.ndarray, np.ndarray]:
        """Tokenise with the context and run the text encoder: states (1, T, H), mask (1, T)."""
        m = self.manifest
        t = time.perf_counter()
        template = m.text.training_prompt if self.options.prompt == "training" else m.text.deployment_prompt
        ids = build_input_ids(self._tokenizer, self._context.turns, turn, template,
                              self._text_cfg)[-self._text_tokens:]
        pad_to = self._text_tokens if m.fusion.padding == "exact" else None
        ids2, mask2 = pad_batch([ids], pad_to, m.text.pad_id)
        timings.tokenize_ms = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        states = self._text.encode(ids2, mask2)
        timings.text_encoder_ms = (time.perf_counter() - t) * 1e3
        return states, mask2

    def _fuse(self, states: np.ndarray, text_mask: np.ndarray, face_embeddings: np.ndarray,
              timings: StageTimings) -> np.ndarray:
        """Fusion + softmax: returns (7,) float64 probabilities in LABELS order."""
        t = time.perf_counter()
        face_emb, face_mask = pad_faces(face_embeddings, self.manifest.fusion)
        logits = self._fusion.logits(states, text_mask, face_emb, face_mask)
        probs = softmax(logits)[0]
        timings.fusion_ms = (time.perf_counter() - t) * 1e3
        return probs

    # --- neutral faces, reset, stats, close ----------------------------------------------
    def register_neutral(self, person_id: str, image: Buffer, fmt: str = "jpeg",
                         width: Optional[int] = None, height: Optional[int] = None) -> None:
        """Register ``person_id``'s neutral face from one image (the centred confident face).

        Raises FrameDecodeError for undecodable data and NeutralFaceError when no face qualifies.
        """
        self._check_open()
        if not isinstance(person_id, str) or not person_id:
            raise ValueError("person_id must be a non-empty string")
        frame = decode_frame(image, fmt, width, height)
        with self._turn_lock:
            self._pause_worker()
            try:
                faces = self._detector.detect(frame.image, frame.channel_order)
            finally:
                self._resume_worker()
            k = choose_active(faces, frame.width, min_confidence=self._track_options.min_confidence,
                              min_size=self._track_options.min_size)
            if k is None:
                raise NeutralFaceError(f"no face above the thresholds in the neutral image for {person_id!r} "
                                       f"({len(faces)} detected)")
            self._neutral[person_id] = self._pre.preprocess(frame.image, faces[k].box, frame.channel_order)
        log.info("registered neutral face for %r", person_id)

    def reset(self) -> None:
        """Start a new dialogue: forget the context (buffered frames are kept)."""
        self._check_open()
        with self._turn_lock:
            self._context.reset()
            self._stream_reset.set()
        log.info("dialogue reset")

    def stats(self) -> EngineStats:
        """A snapshot of the counters."""
        with self._stats_lock:  # counters are plain ints: no need to stop the worker
            c = self._vision.counters
            s = self._stats
            return EngineStats(
                frames_received=s.frames_received, frames_refused=self._ring.refused,
                frames_decoded=c.frames_decoded, decode_errors=c.decode_errors,
                frames_dropped=c.frames_dropped, frames_strided=c.frames_strided,
                frames_focused=c.frames_focused, faces_encoded_stream=c.faces_encoded_stream,
                out_of_order_frames=self._ring.out_of_order, faces_found=c.faces_found, turns=s.turns,
                robot_turns=s.robot_turns, turn_errors=s.turn_errors, frames_tail=s.frames_tail,
                faces_encoded_tail=s.faces_encoded_tail, faces_reused=s.faces_reused,
                utterance_hints=s.utterance_hints, hints_used=s.hints_used,
                follow_on_turns=s.follow_on_turns,
                worker_running=bool(self._worker and self._worker.is_alive()),
                untrained_components=list(s.untrained_components))

    def wait_idle(self, timeout: float = 10.0) -> bool:
        """Block until the worker has processed every frame pushed so far (tests, offline runs)."""
        deadline = time.monotonic() + timeout
        while self._worker is not None and self._worker.is_alive():
            if (self._next >= self._ring.next_index and not self._vision.pending
                    and not self._hint_dirty.is_set()):
                return True
            if time.monotonic() > deadline:
                return False
            time.sleep(0.005)
        return True

    def close(self) -> None:
        """Stop the worker thread and release the sessions (call it, or use ``with``: the worker
        thread holds a reference to the engine, so it is not stopped by garbage collection)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._ring.wake()
        if self._worker is not None:
            self._worker.join(timeout=5.0)
        self._bundle.sessions.clear()

    def __enter__(self) -> "Engine":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
