"""The face side of one turn: which faces of its window go into the fusion, and their embeddings.

``turn_faces`` selects the window's frames by timestamp, processes those the worker has not
reached (the tail), then runs a fresh ``SpeakerTrack`` over the window's detections in timestamp
order. That window track defines the face sequence (one person) and the neutral face (its first
face, or a registered neutral): a pure function of the window's detections, so the worker and the
no-worker path give the same sequence. Stored crops and embeddings are reused when they belong to
the same face and neutral; the rest is computed now. ``TurnFaceRequest.face_limit`` bounds the
faces encoded here: beyond it a uniform subset is used (the first face, the neutral, kept).
"""

from __future__ import annotations

import enum
import typing
from dataclasses import dataclass, field
from typing import Hashable, Literal, Optional

import numpy as np

from ugotme.runtime.vision.active_speaker import SpeakerTrack
from ugotme.runtime.frames.store import FrameStatus, FrameStore
from ugotme.runtime.notes import Note, NoteCode
from ugotme.runtime.results import UsedFace
from ugotme.runtime.frames.ring import FrameRef
from ugotme.runtime.vision.face_speculation import FaceSpeculation

__all__ = ["TurnFaceRequest", "TurnFaces", "turn_faces", "face_notes", "select_frames", "FRAME_SELECTIONS",
           "FrameSelection"]

FrameSelection = Literal["first", "uniform"]  # EngineOptions.frame_selection
FRAME_SELECTIONS: tuple[str, ...] = typing.get_args(FrameSelection)


def select_frames(n: int, max_frames: int, mode: str) -> list[int]:
    """Which of n sequence positions to keep: the first max_frames, or max_frames spread uniformly
    (always including the first, the neutral face)."""
    if n <= max_frames:
        return list(range(n))
    if mode == "first":
        return list(range(max_frames))
    if mode == "uniform":
        return sorted(set(np.linspace(0, n - 1, max_frames).round().astype(int).tolist()))
    raise ValueError(f"frame selection {mode!r} not in {FRAME_SELECTIONS}")


@dataclass(frozen=True)
class TurnFaceRequest:
    """What a turn asks of its faces.

    neutral: a registered neutral face (3, S, S) float32 of the known person ``neutral_id``; None:
      the first face of the window's sequence.
    neutral_anchor: "window" (as in training) or "segment": the worker's anchor when it precedes
      the window and overlaps the sequence's first face (every speculative embedding reusable).
    tail_limit: at most this many unprocessed frames are processed now (spread uniformly; the
      others marked strided); None: all. tail_limit_with_faces: the same bound when the processed
      frames already hold a speaker face. face_limit: at most this many faces encoded now; None: all.
    process_tail: False: frames the worker has not reached are left to it and counted as skipped
      (a turn that does not fuse faces only counts them: no detection at its end).
    encode_threads: faces encoded now are split over this many threads (2: both cores).
    """

    max_frames: int
    selection: str = "first"
    neutral: Optional[np.ndarray] = None
    neutral_id: Optional[str] = None
    neutral_anchor: str = "window"
    tail_limit: Optional[int] = None
    tail_limit_with_faces: Optional[int] = None
    face_limit: Optional[int] = None
    process_tail: bool = True
    encode_threads: int = 1


@dataclass
class TurnFaces:
    """The face side of one turn: embeddings (N, D) float32 of the sequence's selected frames
    (N = ``faces``; N = 0 when the store does not encode)."""

    embeddings: np.ndarray
    frames_in_window: int
    frames_with_face: int  # frames of the window whose face belongs to the sequence
    frames_skipped: int  # strided + faces not selected (beyond max_frames, over the face limit)
    tail_frames: int  # frames detected at the turn's end (not streamed)
    tail_encoded: int  # faces encoded at the turn's end
    reused: int  # embeddings taken from the worker's speculation
    notes: list[Note] = field(default_factory=list)
    frames_failed: int = 0  # undecodable, overwritten before processing, or uncroppable
    faces: int = -1  # usable speaker faces selected (= len(embeddings) when encoding)
    used: list[UsedFace] = field(default_factory=list)  # those faces: stamp, seq, box, score

    def __post_init__(self) -> None:
        if self.faces < 0:
            self.faces = len(self.embeddings)


class NeutralSource(enum.Enum):
    """Whose face a sequence is normalised against."""

    REGISTERED = "registered"  # the known person's registered neutral face
    SEGMENT = "segment"  # the worker's anchor (neutral_anchor="segment")
    WINDOW = "window"  # the sequence's own first face


def _neutral_for(spec: FaceSpeculation, first: tuple[FrameRef, int], req: TurnFaceRequest
                 ) -> tuple[Hashable, NeutralSource]:
    """The key of the neutral face for a sequence starting with ``first``, and where it comes from."""
    if req.neutral is not None:
        return ("person", req.neutral_id), NeutralSource.REGISTERED
    if req.neutral_anchor == "segment" and spec.anchor_fits(first):
        return spec.anchor, NeutralSource.SEGMENT
    ref, k = first
    return (ref.index, k), NeutralSource.WINDOW


@dataclass
class _Window:
    """The window track's outcome: the speaker sequence and what was counted on the way."""

    seq: list[tuple[FrameRef, int]]
    tail: int
    strided: int
    failed: int
    notes: list[Note]


def _track_window(store: FrameStore, refs: list[FrameRef], req: TurnFaceRequest) -> _Window:
    """Process the unreached frames (within the tail limits) and run the window track."""
    notes: list[Note] = []
    todo = [ref for ref in refs if not store.has(ref)] if req.process_tail else []
    tail_limit = req.tail_limit
    if todo and req.tail_limit_with_faces is not None and any(store.has_any_crop(r) for r in refs):
        tail_limit = (req.tail_limit_with_faces if tail_limit is None
                      else min(tail_limit, req.tail_limit_with_faces))
    if tail_limit is not None and len(todo) > tail_limit:
        keep = set(select_frames(len(todo), tail_limit, "uniform"))
        for i, ref in enumerate(todo):
            if i not in keep:
                store.mark_strided(ref, turn_end=True)
        notes.append(Note(NoteCode.TAIL_FRAMES_SKIPPED, {"frames": len(todo) - len(keep)}))
        todo = [ref for i, ref in enumerate(todo) if i in keep]
    todo_index = {ref.index for ref in todo}
    # In timestamp order; unprocessed frames are detected and cropped in the same pass.
    track = SpeakerTrack(store.track_options)
    seq: list[tuple[FrameRef, int]] = []
    strided = failed = 0
    for ref in refs:
        if ref.index in todo_index:
            done = store.process(ref, track)
            if done.status != FrameStatus.OK:
                failed += 1
                continue
            k = done.pick
        else:
            status = store.status(ref)
            if status == FrameStatus.STRIDED or (status == FrameStatus.EMPTY and not req.process_tail):
                strided += 1
                continue
            if status != FrameStatus.OK:
                failed += 1
                continue
            k = track.update(store.faces(ref), store.width(ref))
        if k is not None:
            seq.append((ref, int(k)))
    if track.switches:
        notes.append(Note(NoteCode.TRACK_REACQUIRED, {"switches": track.switches}))
    return _Window(seq, len(todo), strided, failed, notes)


def _limit_faces(store: FrameStore, spec: FaceSpeculation, keep: list[tuple[FrameRef, int]],
                 req: TurnFaceRequest, notes: list[Note]) -> list[tuple[FrameRef, int]]:
    """Keep at most ``face_limit`` of the faces that need encoding now (a uniform subset; faces
    already encoded cost nothing and stay)."""
    if not keep or req.face_limit is None:
        return keep
    neutral_key, _ = _neutral_for(spec, keep[0], req)
    need = [i for i, (ref, k) in enumerate(keep)
            if not store.has_crop(ref, k) or not store.has_embedding(ref, store.key(neutral_key, k))]
    if len(need) <= req.face_limit:
        return keep
    chosen = {need[j] for j in select_frames(len(need), req.face_limit, "uniform")}
    dropped = set(need) - chosen
    notes.append(Note(NoteCode.TAIL_FACES_LIMITED, {"needed": len(need), "limit": req.face_limit,
                                                    "used": len(chosen)}))
    return [f for i, f in enumerate(keep) if i not in dropped]


def _used(store: FrameStore, faces: list[tuple[FrameRef, int]]) -> list[UsedFace]:
    """The selected faces as plain values (read now: the slots may be reused after the turn)."""
    out = []
    for ref, k in faces:
        box = store.faces(ref)[k]
        out.append(UsedFace(int(ref.seq), float(ref.timestamp), tuple(float(v) for v in box.box),  # type: ignore[arg-type]
                            float(box.score)))
    return out


def turn_faces(store: FrameStore, spec: FaceSpeculation, refs: list[FrameRef], req: TurnFaceRequest) -> TurnFaces:
    """Face embeddings for the frames ``refs`` (one turn's window, sorted by timestamp).

    Counting: ``frames_skipped`` = strided + faces not selected (max_frames, face_limit);
    ``frames_failed`` = undecodable, overwritten before processing, or uncroppable.
    """
    win = _track_window(store, refs, req)
    notes = win.notes
    keep = [win.seq[i] for i in select_frames(len(win.seq), req.max_frames, req.selection)]
    empty = np.zeros((0, store.dim), np.float32)
    if not store.encode:  # detected and counted only: no crops re-taken, nothing encoded
        usable = [(ref, k) for ref, k in keep if store.has_crop(ref, k) or store.croppable(ref, k)]
        return TurnFaces(empty, len(refs), len(win.seq), win.strided + len(win.seq) - len(keep), win.tail,
                         0, 0, notes, win.failed + len(keep) - len(usable), faces=len(usable),
                         used=_used(store, usable))
    keep = _limit_faces(store, spec, keep, req, notes)
    # crops of the window track's faces (the worker may have cropped another face)
    usable = [(ref, k) for ref, k in keep if store.has_crop(ref, k) or store.recrop(ref, k)]
    failed = win.failed + len(keep) - len(usable)
    skipped = win.strided + len(win.seq) - len(keep)
    if not usable:
        return TurnFaces(empty, len(refs), len(win.seq), skipped, win.tail, 0, 0, notes, failed)
    neutral_key, source = _neutral_for(spec, usable[0], req)
    if source is NeutralSource.REGISTERED:
        neutral_face = req.neutral
    elif source is NeutralSource.SEGMENT:
        notes.append(Note(NoteCode.SEGMENT_NEUTRAL))
        neutral_face = spec.anchor_face
    else:
        neutral_face = np.zeros(spec.anchor_face.shape, np.float32)
        store.preprocess_crop(usable[0][0].slot, neutral_face)
    keys = [store.key(neutral_key, k) for _, k in usable]
    missing = [(ref.slot, key) for (ref, _), key in zip(usable, keys) if not store.has_embedding(ref, key)]
    if missing:
        store.encode_slots([m[0] for m in missing], [m[1] for m in missing], neutral_face,  # type: ignore[arg-type]
                           threads=req.encode_threads)
    emb = np.stack([store.embedding(ref) for ref, _ in usable]).astype(np.float32, copy=False)
    return TurnFaces(emb, len(refs), len(win.seq), skipped, win.tail, len(missing),
                     len(usable) - len(missing), notes, failed, used=_used(store, usable))


def face_notes(faces: TurnFaces, *, fused: bool, use_faces: str, encoder_trained: bool) -> list[Note]:
    """Why a turn was answered from text alone, if it was (``fused``: faces go into the fusion)."""
    if faces.frames_in_window == 0:
        return [Note(NoteCode.NO_FRAMES)]
    if faces.faces == 0:
        return [Note(NoteCode.NO_SPEAKER_FACE)]
    if not fused:
        return [Note(NoteCode.FACES_NOT_USED, {"faces": faces.faces, "use_faces": use_faces,
                                               "encoder": "trained" if encoder_trained else "untrained"})]
    return []
