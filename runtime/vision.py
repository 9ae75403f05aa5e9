"""Per-frame vision facts and the face sequence of one utterance.

``VisionCache`` holds, per ring slot (so it spans exactly the ring's time), what processing a
frame produced: decode status, all detected faces, a 160x160 uint8 crop of one face and, when
computed, that face's embedding together with the key of the neutral face it was encoded against.
Storage is preallocated (``np.zeros``: pages are committed only when used).

Who computes what (see ``engine.py`` for the threads):

* the streaming worker processes every new frame as it arrives: decode -> MTCNN -> a running
  ``SpeakerTrack`` (reset at every turn end) picks the speculative speaker face -> crop; and it
  encodes those crops speculatively against its anchor, the first face of its running track;
* at a turn's end, :meth:`VisionCache.turn_faces` selects the window's frames by timestamp,
  processes those the worker has not reached (the tail), then re-runs a fresh ``SpeakerTrack``
  over the window's cached detections in timestamp order. That window track defines the face
  sequence (one person) and the neutral face (its first face, or a registered neutral). It is a
  pure function of the window's detections, so the worker and the no-worker path give the same
  sequence. A cached crop or embedding is reused only when it belongs to the same face of the
  frame and (for embeddings) was encoded against the same neutral; everything else is computed
  in the tail. The worker's speculation therefore pays off fully when the utterance's first face
  is the first face the worker saw after the previous turn ended, and decode + detection (the
  expensive part) are always streamed. With ``neutral_anchor="segment"`` the neutral face is that
  first face seen since the previous turn (when it overlaps the sequence's first face), so every
  speculative embedding is reusable and only the last frames are processed at the turn's end.
* :meth:`VisionCache.begin_segment` (an utterance-start hint) replays the running track from the
  hinted start over the cached detections, so the anchor is the first speaker face at/after it:
  the window track of a turn starting there picks the same faces and the same neutral, and every
  speculative embedding is reused (results equal the no-worker path's).
* ``face_limit`` bounds the faces encoded at a turn's end: beyond it a uniform subset of the
  faces to encode is used (first face kept as neutral) and the rest count as skipped.
* focus detection (``focus_every`` >= 2, the worker only): while the running track holds the
  speaker (matched in the last processed frame), the worker runs MTCNN only in a region three
  face widths wide around the speaker's box, for faces of at least half its size
  (``FaceDetector.detect_region``), and the whole frame again every ``focus_every``-th
  processed frame and whenever the track is empty or lost, so another face entering the scene
  is seen within ``focus_every`` frames. A focused frame's detections hold only faces inside
  the region; the window track replays them like any other. Frames processed at a turn's end
  and the no-worker path always use the whole frame, so with focus on their boxes may differ
  from the worker's by the detection scale (the region is searched at up to 320 px, the frame
  at ``detect_max_side``).
* ``encode=False`` (the Engine does not feed faces to the fusion, e.g. an untrained face
  encoder): faces are detected, tracked and counted, but no crop is encoded (no speculative
  work, no tail encoding): ``TurnFaces.embeddings`` is empty and ``faces`` counts them.
* ``speculate_limit`` (the Engine sets max_frames with "first" frame selection): the worker
  encodes at most that many faces per utterance; the later ones are never selected.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Hashable, Optional

import numpy as np

from .active_speaker import SpeakerTrack, TrackOptions
from .boxes import iou_matrix
from .errors import FrameDecodeError, UGotMeError
from .face_encoder import FaceEncoder
from .face_preprocess import FacePreprocessor, NeutralNormaliser
from .jpeg import decode_frame
from .mtcnn import FaceDetector
from .results import FaceBox
from .ring_buffer import FrameRef, FrameRing

log = logging.getLogger(__name__)

EMPTY, OK, DECODE_ERROR, STRIDED, DROPPED = 0, 1, 2, 3, 4
FRAME_SELECTIONS: tuple[str, ...] = ("first", "uniform")


@dataclass
class VisionCounters:
    frames_decoded: int = 0
    decode_errors: int = 0
    frames_dropped: int = 0  # overwritten in the ring before or while being processed
    frames_strided: int = 0
    faces_found: int = 0  # processed frames with at least one speaker candidate
    frames_focused: int = 0  # frames the worker detected in the speaker's region only
    faces_encoded_stream: int = 0  # faces the worker encoded speculatively while streaming


@dataclass
class TurnFaces:
    """The face side of one turn: embeddings (N, D) float32 of the sequence's selected frames
    (N = ``faces``; N = 0 when the cache does not encode)."""

    embeddings: np.ndarray
    frames_in_window: int
    frames_with_face: int  # frames of the window whose face belongs to the sequence
    frames_skipped: int  # strided + faces not selected (beyond max_frames, over the face limit)
    tail_frames: int  # frames detected at the turn's end (not streamed)
    tail_encoded: int  # faces encoded at the turn's end
    reused: int  # embeddings taken from the worker's speculation
    notes: list[str] = field(default_factory=list)
    frames_failed: int = 0  # undecodable, overwritten before processing, or uncroppable
    faces: int = -1  # usable speaker faces selected (= len(embeddings) when encoding); set in __post_init__

    def __post_init__(self) -> None:
        if self.faces < 0:
            self.faces = len(self.embeddings)


FOCUS_WIDTHS = 3.0  # the focus region is this many face widths wide (and high), centred on the box
FOCUS_MIN_FACE = 0.5  # ... and searched for faces of at least this fraction of the box's side


def focus_region(box: tuple[float, float, float, float], min_size: float
                 ) -> tuple[tuple[float, float, float, float], float]:
    """The region around a tracked speaker box and the smallest face to search in it (never
    below the track's own ``min_size``: smaller faces could not be the speaker anyway)."""
    x1, y1, x2, y2 = box
    side = max(x2 - x1, y2 - y1)
    cx, cy = (x1 + x2) / 2.0, (y1 + y2) / 2.0
    half = FOCUS_WIDTHS * side / 2.0
    min_face = max(float(min_size), FOCUS_MIN_FACE * min(x2 - x1, y2 - y1), 1.0)
    return (cx - half, cy - half, cx + half, cy + half), min_face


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


class VisionCache:
    """Per-slot vision facts for one ring (not thread-safe: the Engine serialises access)."""

    def __init__(self, ring: FrameRing, detector: FaceDetector, preprocessor: FacePreprocessor,
                 encoder: Optional[FaceEncoder], track_options: TrackOptions, normaliser: NeutralNormaliser,
                 focus_every: int = 0, encode: bool = True,
                 speculate_limit: Optional[int] = None, face_dim: Optional[int] = None) -> None:
        """encoder: None only with ``encode=False`` (then ``face_dim`` gives the embedding size)."""
        if focus_every < 0:
            raise ValueError(f"focus_every must be >= 0, got {focus_every}")
        if encoder is None and (encode or face_dim is None):
            raise ValueError("a VisionCache without a face encoder needs encode=False and face_dim")
        cap = ring.capacity
        size = preprocessor.size
        self.ring = ring
        self.detector = detector
        self.pre = preprocessor
        self.encoder = encoder
        self.track_options = track_options
        self.normaliser = normaliser
        self.focus_every = focus_every  # 0 / 1: every frame is detected whole
        self.encode = encode
        # "first" frame selection uses a sequence's first max_frames faces only: the worker
        # encodes no more than that many per utterance (later ones could never be selected)
        self.speculate_limit = speculate_limit
        self._speculated = 0
        self._since_full = 0  # focused frames since the last whole-frame detection
        self.counters = VisionCounters()
        self._index = np.full(cap, -1, np.int64)
        self._status = np.zeros(cap, np.int8)
        self._width = np.zeros(cap, np.int64)
        self._height = np.zeros(cap, np.int64)
        self._faces: list[Optional[list[FaceBox]]] = [None] * cap
        self._crop_face = np.full(cap, -1, np.int64)  # face index whose crop is stored
        # crops in the config's channel order; none are kept when nothing is encoded (that saves
        # the resident 49 MB a full 640-slot ring of 160x160 crops takes)
        self._crops = np.zeros((cap if encode else 0, size, size, 3), np.uint8)
        self.dim = encoder.dim if encoder is not None else int(face_dim)
        self._emb = np.zeros((cap, self.dim if encode else 0), np.float32)
        self._emb_key: list[Optional[Hashable]] = [None] * cap
        self._batch = np.zeros((encoder.max_batch if encode else 0, 3, size, size), np.float32)
        self._one = np.zeros((1, 3, size, size), np.float32)
        # the worker's speculation
        self.stream_track = SpeakerTrack(track_options)
        self._anchor: Optional[tuple[int, int]] = None  # (ring index, face index)
        self._anchor_ts = 0.0
        self._anchor_box: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        self._anchor_face = np.zeros((3, size, size), np.float32)
        self._pending: list[int] = []  # slots with a speculative crop still to encode
        # set by begin_segment (an utterance-start hint): frames stamped before it are not
        # speculated on, and a known person's registered neutral replaces the anchor
        self._segment_start: Optional[float] = None
        self._person_key: Optional[Hashable] = None
        self._person_face: Optional[np.ndarray] = None

    # --- per frame ----------------------------------------------------------------------
    def has(self, ref: FrameRef) -> bool:
        return int(self._index[ref.slot]) == ref.index

    def mark_strided(self, ref: FrameRef) -> None:
        self._store_status(ref, STRIDED)
        self.counters.frames_strided += 1

    def _store_status(self, ref: FrameRef, status: int) -> None:
        s = ref.slot
        self._index[s], self._status[s] = ref.index, status
        self._faces[s] = None
        self._crop_face[s] = -1
        self._emb_key[s] = None

    def _decode(self, ref: FrameRef):
        try:
            return decode_frame(self.ring.data(ref), ref.fmt, ref.width, ref.height)
        except FrameDecodeError as exc:
            if self.ring.is_current(ref):
                log.debug("frame seq %d: %s", ref.seq, exc)
                self._store_status(ref, DECODE_ERROR)
                self.counters.decode_errors += 1
            else:
                self.counters.frames_dropped += 1
            return None

    def _crop_into(self, slot: int, image: np.ndarray, order: str, face: FaceBox) -> bool:
        if not self.encode:  # only whether it could be cropped (no pixels are kept)
            return self._box_inside(face.box, image.shape[1], image.shape[0])
        try:
            crop = self.pre.crop(image, face.box)
        except (UGotMeError, ValueError) as exc:  # box outside the frame
            log.debug("crop failed: %s", exc)
            return False
        self._crops[slot] = crop if order == self.pre.config.channel_order else crop[:, :, ::-1]
        return True

    def process(self, ref: FrameRef, speculative: bool,
                track: Optional[SpeakerTrack] = None) -> tuple[int, Optional[int]]:
        """Decode + detect one frame into its slot and crop the face that ``track`` picks (the
        worker's running track with ``speculative``, whose crop is then queued for speculative
        encoding). Returns (status, picked face index or None)."""
        if not self.ring.is_current(ref):
            self.counters.frames_dropped += 1
            return DROPPED, None
        frame = self._decode(ref)
        if frame is None:
            return DECODE_ERROR, None
        s = ref.slot
        tracker = self.stream_track if speculative else track
        if speculative and self._segment_start is not None and ref.timestamp < self._segment_start:
            tracker = None  # a late frame from before the utterance began: not speculated on
        faces = self._detect(frame, tracker if speculative else None)
        pick = tracker.update(faces, frame.width) if tracker is not None else None
        cropped = pick is not None and self._crop_into(s, frame.image, frame.channel_order, faces[pick])
        if not self.ring.is_current(ref):  # overwritten while we read it: discard everything
            self.counters.frames_dropped += 1
            return DROPPED, None
        self._index[s], self._status[s], self._width[s] = ref.index, OK, frame.width
        self._height[s] = frame.image.shape[0]
        self._faces[s] = faces
        self._crop_face[s] = pick if cropped else -1
        self._emb_key[s] = None
        self.counters.frames_decoded += 1
        if any(f.score >= self.track_options.min_confidence for f in faces):
            self.counters.faces_found += 1
        if cropped and speculative and tracker is not None:
            self._speculate(ref, int(pick))
        return OK, pick

    def _detect(self, frame, tracker: Optional[SpeakerTrack]) -> list[FaceBox]:
        """Whole-frame detection, or (the worker, focus on, the speaker tracked in the previous
        processed frame, not yet due for a whole frame) detection in the speaker's region."""
        if (tracker is not None and self.focus_every >= 2 and tracker.box is not None
                and tracker.lost_frames == 0 and self._since_full < self.focus_every - 1):
            region, min_face = focus_region(tracker.box, self.track_options.min_size)
            self._since_full += 1
            self.counters.frames_focused += 1
            return self.detector.detect_region(frame.image, region, min_face, frame.channel_order)
        self._since_full = 0
        return self.detector.detect(frame.image, frame.channel_order)

    def _speculate(self, ref: FrameRef, k: int) -> None:
        """Queue the stored crop of ``ref`` (face k) for speculative encoding; the first one
        since the stream was reset becomes the anchor."""
        s = ref.slot
        if not self.encode:
            return
        if self._anchor is None:
            self._anchor = (ref.index, k)
            self._anchor_ts, self._anchor_box = ref.timestamp, tuple(self._faces[s][k].box)
            self._preprocess_slot(s, self._anchor_face)
        if self.speculate_limit is not None and self._speculated >= self.speculate_limit:
            return
        self._speculated += 1
        self._pending.append(s)

    def _recrop(self, ref: FrameRef, k: int) -> bool:
        frame = self._decode(ref)
        if frame is None:
            return False
        ok = self._crop_into(ref.slot, frame.image, frame.channel_order, self._faces[ref.slot][k])
        if not self.ring.is_current(ref):
            return False
        self._crop_face[ref.slot] = k if ok else -1
        self._emb_key[ref.slot] = None
        return ok

    def _preprocess_slot(self, slot: int, out: np.ndarray) -> None:
        s = self.pre.size
        self.pre.preprocess(self._crops[slot], (0, 0, s, s), self.pre.config.channel_order, out=out)

    def _key(self, neutral_key: Hashable, k: int) -> Hashable:
        return ("none", k) if self.normaliser.mode == "none" else (neutral_key, k)

    def _encode_slots(self, slots: list[int], keys: list[Hashable], neutral: np.ndarray) -> None:
        """Encode the stored crops of ``slots`` against ``neutral`` (3, S, S) float32."""
        self.normaliser.reset(neutral)
        for i in range(0, len(slots), len(self._batch)):
            chunk = slots[i:i + len(self._batch)]
            batch = self._batch[:len(chunk)]
            for j, slot in enumerate(chunk):
                self._preprocess_slot(slot, batch[j])
            emb = self.encoder.encode(self.normaliser.apply(batch, out=batch))
            for j, slot in enumerate(chunk):
                self._emb[slot] = emb[j]
                self._emb_key[slot] = keys[i + j]

    def flush_speculative(self, max_batch: Optional[int] = None) -> int:
        """Encode pending speculative crops against the worker's neutral (the anchor, or the
        hinted person's registered neutral). Returns faces encoded."""
        if not self._pending or self._anchor is None:
            return 0
        take = self._pending[:max_batch or len(self._pending)]
        slots = [s for s in take if self._crop_face[s] >= 0]
        if self._person_face is not None:
            neutral_key, neutral_face = self._person_key, self._person_face
        else:
            neutral_key, neutral_face = self._anchor, self._anchor_face
        keys = [self._key(neutral_key, int(self._crop_face[s])) for s in slots]
        self._encode_slots(slots, keys, neutral_face)
        self.counters.faces_encoded_stream += len(slots)
        del self._pending[:len(take)]  # only now: wait_idle() watches pending
        return len(slots)

    @property
    def pending(self) -> int:
        return len(self._pending)

    def reset_stream(self) -> None:
        """A turn ended: the next utterance starts a new running track and anchor."""
        self.stream_track.reset()
        self._since_full = 0
        self._speculated = 0
        self._anchor = None
        self._pending.clear()
        self._segment_start = None
        self._person_key = self._person_face = None

    def begin_segment(self, start: float, neutral: Optional[np.ndarray] = None,
                      neutral_id: Optional[str] = None) -> int:
        """An utterance started at ``start`` (a hint): restart the speculation there.

        The running track is replayed over the cached detections of the frames stamped at or
        after ``start`` that were already processed, in timestamp order (exactly what the
        window track of a turn starting at ``start`` does), so the anchor becomes the first
        speaker face at/after ``start`` and those crops are queued again; later frames continue
        the same track as they arrive. ``neutral`` (3, S, S) float32: the registered neutral face
        of the known person ``neutral_id``, encoded against instead of the anchor. Returns the
        number of crops queued.
        """
        self.reset_stream()
        self._segment_start = float(start)
        if neutral is not None:
            self._person_key, self._person_face = ("person", neutral_id), neutral
        for ref in self.ring.window(float(start), np.inf):
            s = ref.slot
            if not self.has(ref) or self._status[s] != OK:
                continue  # not reached yet (the worker speculates on it when it gets there)
            k = self.stream_track.update(self._faces[s], int(self._width[s]))
            if k is None:
                continue
            if not self.encode:
                continue  # the track is replayed; nothing to crop or encode
            if self._crop_face[s] != k and not self._recrop(ref, int(k)):
                continue
            self._speculate(ref, int(k))
        return len(self._pending)

    # --- per turn -----------------------------------------------------------------------
    def _segment_anchor_fits(self, first: tuple[FrameRef, int]) -> bool:
        if self._anchor is None:
            return False
        ref, k = first
        if self._anchor == (ref.index, k):
            return True
        if self._anchor_ts > ref.timestamp:
            return False
        box = self._faces[ref.slot][k].box
        iou = iou_matrix(np.array([self._anchor_box]), np.array([box]))[0, 0]
        return bool(iou >= self.track_options.iou_threshold)

    def turn_faces(self, refs: list[FrameRef], max_frames: int, selection: str,
                   neutral: Optional[np.ndarray], neutral_id: Optional[str],
                   tail_limit: Optional[int] = None, neutral_anchor: str = "window",
                   face_limit: Optional[int] = None,
                   tail_limit_with_faces: Optional[int] = None) -> TurnFaces:
        """Face embeddings for the frames ``refs`` (one turn's window, sorted by timestamp).

        neutral: a registered neutral face (3, S, S) float32 of the known person (neutral_id), or
        None: the first face of the window's sequence.
        neutral_anchor: "window": the neutral is the first face of the window's sequence (as in
        training). "segment": the worker's anchor, the first face of its running track since the
        previous turn ended, when it precedes the window and overlaps the sequence's first face
        (IoU >= the track threshold), so the worker's speculative embeddings are all reusable;
        otherwise as "window". Without a worker there is no anchor and "segment" acts as "window".
        tail_limit: at most this many not-yet-processed frames are processed now (spread
        uniformly; the others are marked strided), bounding the turn's latency when the worker
        has fallen behind. None: all of them.
        tail_limit_with_faces: the same bound when the frames already processed hold a speaker
        face (the turn has streamed faces: the last frames are the least needed); None:
        tail_limit applies either way.
        face_limit: when more than this many of the selected faces (``selection`` applied first,
        as in training) need (re)encoding now (no reusable speculative embedding: the neutral
        face differs from the worker's anchor, or the tail was long), only a uniform subset of
        ``face_limit`` of them is encoded and used (the first face, the neutral, always kept;
        faces already encoded are kept too); the others count as skipped and a note says so.
        None: no limit.
        Counting: ``frames_skipped`` = strided + faces not selected (max_frames, face_limit);
        ``frames_failed`` = undecodable, overwritten before processing, or uncroppable.
        """
        notes: list[str] = []
        todo = [ref for ref in refs if not self.has(ref)]
        if todo and tail_limit_with_faces is not None and any(
                self.has(r) and self._status[r.slot] == OK and self._crop_face[r.slot] >= 0 for r in refs):
            tail_limit = (tail_limit_with_faces if tail_limit is None
                          else min(tail_limit, tail_limit_with_faces))
        if tail_limit is not None and len(todo) > tail_limit:
            keep = set(select_frames(len(todo), tail_limit, "uniform"))
            for i, ref in enumerate(todo):
                if i not in keep:
                    self.mark_strided(ref)
            notes.append(f"{len(todo) - len(keep)} frames the worker had not reached were skipped")
            todo = [ref for i, ref in enumerate(todo) if i in keep]
        tail = len(todo)
        todo_index = {ref.index for ref in todo}
        # The window track, in timestamp order; unprocessed frames are detected and cropped here
        # in the same pass (one decode each).
        track = SpeakerTrack(self.track_options)
        seq: list[tuple[FrameRef, int]] = []
        strided = failed = 0
        for ref in refs:
            s = ref.slot
            if ref.index in todo_index:
                status, k = self.process(ref, speculative=False, track=track)
                if status != OK:
                    failed += 1
                    continue
            elif self.has(ref) and self._status[s] == STRIDED:
                strided += 1
                continue
            elif not self.has(ref) or self._status[s] != OK:
                failed += 1
                continue
            else:
                k = track.update(self._faces[s], int(self._width[s]))
            if k is not None:
                seq.append((ref, int(k)))
        if track.switches:
            notes.append(f"speaker track re-acquired {track.switches} time(s) in the window")
        keep = [seq[i] for i in select_frames(len(seq), max_frames, selection)]
        if not self.encode:  # detected and counted only: no crops re-taken, nothing encoded
            usable_n = sum(1 for ref, k in keep if self._crop_face[ref.slot] == k or self._croppable(ref, k))
            return TurnFaces(np.zeros((0, self.dim), np.float32), len(refs), len(seq),
                             strided + len(seq) - len(keep), tail, 0, 0, notes,
                             failed + len(keep) - usable_n, faces=usable_n)
        if keep and face_limit is not None:
            neutral_key, _ = self._neutral_for(keep[0], neutral, neutral_id, neutral_anchor)
            need = [i for i, (ref, k) in enumerate(keep)
                    if self._crop_face[ref.slot] != k or self._emb_key[ref.slot] != self._key(neutral_key, k)]
            if len(need) > face_limit:
                # faces already encoded cost nothing and stay; of the others a uniform subset
                # (the first face, when among them, stays: it is the neutral)
                chosen = {need[j] for j in select_frames(len(need), face_limit, "uniform")}
                dropped = set(need) - chosen
                keep = [f for i, f in enumerate(keep) if i not in dropped]
                notes.append(f"{len(need)} faces needed encoding at the turn's end (> tail_max_faces "
                             f"{face_limit}): {len(chosen)} of them, spread over the turn, were used")
        # crops of the window track's faces (the worker may have cropped another face)
        usable: list[tuple[FrameRef, int]] = []
        for ref, k in keep:
            if self._crop_face[ref.slot] == k or self._recrop(ref, k):
                usable.append((ref, k))
        failed += len(keep) - len(usable)
        skipped = strided + len(seq) - len(keep)
        if not usable:
            d = self.dim
            return TurnFaces(np.zeros((0, d), np.float32), len(refs), len(seq), skipped, tail, 0, 0,
                             notes, failed)
        neutral_key, note = self._neutral_for(usable[0], neutral, neutral_id, neutral_anchor)
        if note:
            notes.append(note)
        if neutral is not None:
            neutral_face = neutral
        elif note:  # the segment anchor
            neutral_face = self._anchor_face
        else:
            neutral_face = self._one[0]
            self._preprocess_slot(usable[0][0].slot, neutral_face)
        keys = [self._key(neutral_key, k) for _, k in usable]
        missing = [(ref.slot, key) for (ref, _), key in zip(usable, keys) if self._emb_key[ref.slot] != key]
        if missing:
            self._encode_slots([m[0] for m in missing], [m[1] for m in missing], neutral_face)
        emb = np.stack([self._emb[ref.slot] for ref, _ in usable]).astype(np.float32, copy=False)
        return TurnFaces(emb, len(refs), len(seq), skipped, tail, len(missing),
                         len(usable) - len(missing), notes, failed)

    def _croppable(self, ref: FrameRef, k: int) -> bool:
        """Whether face k of a processed frame lies (partly) inside the frame: what a crop
        needs, told from the box alone (no decode)."""
        return self._box_inside(self._faces[ref.slot][k].box, int(self._width[ref.slot]),
                                int(self._height[ref.slot]))

    def _box_inside(self, box: tuple[float, float, float, float], width: int, height: int) -> bool:
        try:
            self.pre.window(box, width, height)
        except (UGotMeError, ValueError):
            return False
        return True

    def _neutral_for(self, first: tuple[FrameRef, int], neutral: Optional[np.ndarray],
                     neutral_id: Optional[str], neutral_anchor: str) -> tuple[Hashable, str]:
        """The key of the neutral face for a sequence starting with ``first`` (and a note when
        the segment anchor is used)."""
        if neutral is not None:
            return ("person", neutral_id), ""
        if neutral_anchor == "segment" and self._segment_anchor_fits(first):
            return self._anchor, "neutral face: the speaker's first face since the previous turn (segment)"
        ref, k = first
        return (ref.index, k), ""
