"""Building an Engine's parts from an opened bundle: the one place that wires them together."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Optional

import numpy as np

from ugotme.runtime.bundle.loader import Bundle
from ugotme.runtime.bundle.manifest import ROLE_FACE, ROLE_TEXT
from ugotme.runtime.bundle.sessions import SessionOptions, make_session
from ugotme.runtime.errors import UGotMeError
from ugotme.runtime.frames.ring import FrameRing
from ugotme.runtime.frames.store import FrameStore
from ugotme.runtime.options import EngineOptions, faces_fused
from ugotme.runtime.scheduling.probe import Probe, no_probe
from ugotme.runtime.scheduling.scheduler import Scheduler
from ugotme.runtime.scheduling.worker import VisionWorker, WorkerOptions
from ugotme.runtime.stats import TurnTally
from ugotme.runtime.text.encoder import TextEncoder
from ugotme.runtime.text.speculation import SpeculationSessions, TextSpeculator
from ugotme.runtime.turn.dialogue import DialogueState
from ugotme.runtime.turn.models import TurnModels
from ugotme.runtime.turn.policy import ExpressionPolicy
from ugotme.runtime.vision.active_speaker import TrackOptions
from ugotme.runtime.vision.face_encoder import FaceEncoder
from ugotme.runtime.vision.face_preprocess import FacePreprocessor, NeutralNormaliser
from ugotme.runtime.vision.face_speculation import FaceSpeculation
from ugotme.runtime.vision.mtcnn import DetectorOptions, FaceDetector

log = logging.getLogger(__name__)

__all__ = ["EngineParts", "assemble"]


@dataclass
class EngineParts:
    """An Engine's parts, each the owner of its own state."""

    bundle: Bundle
    options: EngineOptions
    faces_fused: bool  # a turn's face embeddings reach the fusion
    max_frames: int  # face frames per turn
    ring: FrameRing
    store: FrameStore
    preprocessor: FacePreprocessor
    encoder: Optional[FaceEncoder]
    face_speculation: FaceSpeculation
    dialogue: DialogueState
    scheduler: Scheduler
    worker: VisionWorker
    models: TurnModels
    text_speculator: Optional[TextSpeculator]
    tally: TurnTally


def assemble(bundle: Bundle, options: EngineOptions, probe: Probe = no_probe) -> EngineParts:
    """Every part of an Engine over ``bundle``, wired; no thread is started here."""
    m = bundle.manifest
    v, t = options.vision, options.turn
    fused = faces_fused(t.use_faces, m)
    scheduler = Scheduler(probe)
    encoder = (FaceEncoder(bundle.sessions[ROLE_FACE], m.graphs[ROLE_FACE], max_batch=v.encode_batch,
                           yield_point=scheduler)
               if ROLE_FACE in bundle.sessions else None)
    if fused and encoder is None:
        raise UGotMeError(f"use_faces={t.use_faces!r} needs the face encoder, but the bundle was opened without it")
    if t.use_faces == "auto" and not fused:
        log.warning("face encoder untrained: faces are detected but turns are answered from text alone; the face "
                    "encoder is not %s (use_faces='always' overrides)", "loaded" if encoder is None else "run")
    detector = FaceDetector.from_bundle(bundle, DetectorOptions(detect_max_side=v.detect_max_side), scheduler)
    track = TrackOptions.from_config(m.face, iou_threshold=v.track_iou, max_lost_frames=v.track_max_lost)
    max_frames = min(t.max_frames or m.face.max_frames, m.fusion.max_frames)
    ring = FrameRing(v.ring_capacity, v.max_frame_bytes, v.max_frame_pixels)
    pre = FacePreprocessor(m.face)
    # faces that the fusion will not see are detected and counted but never encoded
    store = FrameStore(ring, detector, pre, encoder, track, NeutralNormaliser(m.face), encode=fused,
                       face_dim=int(m.graphs[ROLE_FACE].outputs[0].shape[-1]))
    face_spec = FaceSpeculation(store, v.focus_every, max_frames if t.frame_selection == "first" else None,
                                refine=v.focus_refine)
    models = TurnModels(bundle, context_turns=t.context_turns, prompt=t.prompt, max_frames=max_frames,
                        policy=(ExpressionPolicy.from_file(t.policy_table, t.seed) if t.policy_table
                                else ExpressionPolicy(seed=t.seed)))
    dialogue = DialogueState(models.context_turns, t.hint_tolerance, on_change=ring.wake, probe=probe)
    worker = VisionWorker(ring, store, face_spec, dialogue, scheduler,
                          WorkerOptions(v.stride, v.stride_backlog, v.encode_batch), probe)
    speculator = None
    if options.speculation.text:
        def sessions() -> SpeculationSessions:
            """(Speculation thread, first partial.) Its own session of the text encoder (no spinning:
            it runs beside the worker); a run holding the cores uses the turn's; when faces do not
            reach the fusion, its text-only answer is speculated too, on the turn's fusion."""
            so = SessionOptions(intra_op_threads=options.speculation.threads,
                                allow_spinning=options.sessions.allow_spinning)
            text = TextEncoder(make_session(bundle.path / bundle.chosen[ROLE_TEXT].file, so),
                               m.graphs[ROLE_TEXT], m.text)
            return SpeculationSessions(text, None if fused else models.fusion, held_text=models.text)
        speculator = TextSpeculator(models, dialogue.context, sessions, store.dim, probe,
                                    try_hold=scheduler.try_hold, hold=options.speculation.hold,
                                    hold_budget_ms=worker.hold_budget_ms)
    return EngineParts(bundle, options, fused, max_frames, ring, store, pre, encoder, face_spec, dialogue,
                       scheduler, worker, models, speculator, TurnTally())


def warm_up(parts: EngineParts) -> float:
    """(Start-up.) One run of each session the turns use, at its largest shapes; returns the ms."""
    t0 = time.perf_counter()
    emb = np.zeros((parts.max_frames, parts.store.dim), np.float32)
    if parts.faces_fused and parts.encoder is not None:
        batch = np.zeros((min(parts.options.vision.encode_batch, parts.max_frames), *parts.preprocessor.shape),
                         np.float32)
        emb = parts.encoder.encode(batch)[:1].repeat(parts.max_frames, axis=0)
    parts.models.warm_up(emb)
    return (time.perf_counter() - t0) * 1e3
