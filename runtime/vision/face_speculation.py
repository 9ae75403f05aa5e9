"""The vision worker's speculation: faces encoded while the person speaks, before the turn arrives.

Each new frame is decoded and detected as it arrives; a running ``SpeakerTrack`` (reset at every
turn end) picks the speaker's face, its crop is stored and queued, and queued crops are encoded in
batches against the anchor, the first face of the running track. A turn reuses an embedding only
when it belongs to the same face of the frame and was encoded against the same neutral
(``turn_faces``), so the speculation pays off fully when the utterance's first face is the first
face the worker saw after the previous turn.

* ``begin_segment`` (an utterance-start hint) replays the running track from the hinted start over
  the stored detections, so the anchor is the first speaker face at/after it: the window track of a
  turn starting there picks the same faces and the same neutral, and every speculative embedding
  is reused (results equal the no-worker path's).
* Focus detection (``focus_every`` >= 2): while the running track holds the speaker (matched in
  the last processed frame), MTCNN runs only in a region ``FOCUS_WIDTHS`` face widths wide around
  the speaker's box, for faces of at least ``FOCUS_MIN_FACE`` of its size, and on the whole frame
  every ``focus_every``-th processed frame and whenever the track is empty or lost, so a face
  entering the scene is seen within ``focus_every`` frames. With ``refine`` a focused frame first
  runs O-Net alone on the speaker's last box (``FaceDetector.refine``, a tenth of the region's
  cost); the region is searched only when O-Net does not find the face there.
* ``speculate_limit``: at most that many faces are encoded per utterance (with "first" frame
  selection the later ones can never be selected).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Hashable, Optional

import numpy as np

from ugotme.runtime.vision.active_speaker import SpeakerTrack
from ugotme.runtime.vision.boxes import iou_matrix
from ugotme.runtime.frames.store import FrameStatus, FrameStore, Processed
from ugotme.runtime.frames.decode import DecodedFrame
from ugotme.runtime.results import FaceBox
from ugotme.runtime.frames.ring import FrameRef

__all__ = ["FaceSpeculation", "SpeculationCounters", "focus_region", "FOCUS_WIDTHS", "FOCUS_MIN_FACE"]

FOCUS_WIDTHS = 3.0  # the focus region is this many face widths wide (and high), centred on the box
FOCUS_MIN_FACE = 0.7  # ... for faces of at least this fraction of the box's side (no face shrinks 30 % a frame)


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


@dataclass
class SpeculationCounters:
    """The worker's speculation counts since start-up (owned by the FaceSpeculation)."""

    frames_focused: int = 0  # frames the worker detected around the tracked speaker only (refined or its region)
    frames_refined: int = 0  # ... of them, found by O-Net alone on the speaker's last box (focus_refine)
    faces_encoded_stream: int = 0  # faces the worker encoded speculatively while streaming


class FaceSpeculation:
    """The worker's running track, anchor and queue of crops to encode (see the module docstring).
    Not thread-safe: written by the worker only; a turn the scheduler granted the store reads it."""

    def __init__(self, store: FrameStore, focus_every: int = 0, speculate_limit: Optional[int] = None,
                 refine: bool = False) -> None:
        if focus_every < 0:
            raise ValueError(f"focus_every must be >= 0, got {focus_every}")
        self.store = store
        self.focus_every = focus_every  # 0 / 1: every frame is detected whole
        self.refine = refine  # focused frames try O-Net on the speaker's last box before the region
        self.speculate_limit = speculate_limit
        self.track = SpeakerTrack(store.track_options)
        self.counters = SpeculationCounters()
        size = store.pre.size
        self.anchor_face = np.zeros((3, size, size), np.float32)  # the anchor, preprocessed
        self._anchor: Optional[tuple[int, int]] = None  # (ring index, face index)
        self._anchor_ts = 0.0
        self._anchor_box: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        self._pending: list[int] = []  # slots with a crop still to encode
        self._speculated = 0
        self._since_full = 0  # focused frames since the last whole-frame detection
        self.focus: Optional[tuple[float, float, float, float]] = None  # the last frame's region (None: whole)
        # set by begin_segment: frames stamped before it are not speculated on, and a known
        # person's registered neutral replaces the anchor
        self._segment_start: Optional[float] = None
        self._person_key: Optional[Hashable] = None
        self._person_face: Optional[np.ndarray] = None

    @property
    def pending(self) -> int:
        """Crops queued and not yet encoded."""
        return len(self._pending)

    def process(self, ref: FrameRef) -> Processed:
        """(Worker.) Decode, detect and track one new frame; queue its speaker crop."""
        track: Optional[SpeakerTrack] = self.track
        if self._segment_start is not None and ref.timestamp < self._segment_start:
            track = None  # a late frame from before the utterance began: not speculated on
        done = self.store.process(ref, track, detect=lambda frame: self._detect(frame, track))
        if done.cropped and track is not None:
            self._queue(ref, int(done.pick))  # type: ignore[arg-type]
        return done

    def _detect(self, frame: DecodedFrame, track: Optional[SpeakerTrack]) -> list[FaceBox]:
        """Whole-frame detection, or (speaker tracked in the previous processed frame, not yet due
        for a whole frame) the speaker refined on its last box or detected in its region."""
        store = self.store
        if (track is not None and self.focus_every >= 2 and track.box is not None
                and track.lost_frames == 0 and self._since_full < self.focus_every - 1):
            self._since_full += 1
            self.counters.frames_focused += 1
            if self.refine:
                face = store.detector.refine(frame.image, track.box, frame.channel_order)
                if face is not None and face.score >= store.track_options.min_confidence:  # else the track drops it
                    self.counters.frames_refined += 1
                    self.focus = track.box
                    return [face]
            region, min_face = focus_region(track.box, store.track_options.min_size)
            self.focus = region
            return store.detector.detect_region(frame.image, region, min_face, frame.channel_order)
        self._since_full = 0
        self.focus = None
        return store.detector.detect(frame.image, frame.channel_order)

    def _queue(self, ref: FrameRef, k: int) -> None:
        """Queue the stored crop of ``ref`` (face k); the first one since the reset is the anchor."""
        if not self.store.encode:
            return
        if self._anchor is None:
            self._anchor = (ref.index, k)
            self._anchor_ts, self._anchor_box = ref.timestamp, tuple(self.store.faces(ref)[k].box)
            self.store.preprocess_crop(ref.slot, self.anchor_face)
        if self.speculate_limit is not None and self._speculated >= self.speculate_limit:
            return
        self._speculated += 1
        self._pending.append(ref.slot)

    def flush(self, limit: Optional[int] = None) -> int:
        """Encode up to ``limit`` queued crops (all when None) against the worker's neutral (the
        anchor, or the hinted person's registered neutral). Returns faces encoded."""
        if not self._pending or self._anchor is None:
            return 0
        store = self.store
        take = self._pending[:limit or len(self._pending)]
        slots = [s for s in take if store.stored_face(s) >= 0]
        if self._person_face is not None:
            neutral_key, neutral_face = self._person_key, self._person_face
        else:
            neutral_key, neutral_face = self._anchor, self.anchor_face
        keys = [store.key(neutral_key, store.stored_face(s)) for s in slots]
        store.encode_slots(slots, keys, neutral_face)
        self.counters.faces_encoded_stream += len(slots)
        del self._pending[:len(take)]  # only now: wait_idle() watches pending
        return len(slots)

    def reset(self) -> None:
        """A turn ended: the next utterance starts a new running track and anchor."""
        self.track.reset()
        self._since_full = 0
        self._speculated = 0
        self._anchor = None
        self._pending.clear()
        self._segment_start = None
        self._person_key = self._person_face = None

    def begin_segment(self, start: float, neutral: Optional[np.ndarray] = None,
                      neutral_id: Optional[str] = None) -> int:
        """An utterance started at ``start`` (a hint): replay the running track over the stored
        detections from ``start`` on and queue their crops again (``neutral``: the registered
        neutral face (3, S, S) float32 of the person ``neutral_id``). Returns crops queued."""
        self.reset()
        self._segment_start = float(start)
        if neutral is not None:
            self._person_key, self._person_face = ("person", neutral_id), neutral
        store = self.store
        for ref in store.ring.window(float(start), np.inf):
            if store.status(ref) != FrameStatus.OK:
                continue  # not reached yet (the worker speculates on it when it gets there)
            k = self.track.update(store.faces(ref), store.width(ref))
            if k is None or not store.encode:
                continue  # the track is replayed; nothing to crop or encode without encoding
            if not store.has_crop(ref, int(k)) and not store.recrop(ref, int(k)):
                continue
            self._queue(ref, int(k))
        return len(self._pending)

    @property
    def anchor(self) -> Optional[tuple[int, int]]:
        """(ring index, face index) of the anchor, or None before the first speaker face."""
        return self._anchor

    def anchor_fits(self, first: tuple[FrameRef, int]) -> bool:
        """Whether the anchor can be the neutral face of a sequence starting with ``first``: it is
        that face, or precedes it and overlaps its box (IoU >= the track threshold)."""
        if self._anchor is None:
            return False
        ref, k = first
        if self._anchor == (ref.index, k):
            return True
        if self._anchor_ts > ref.timestamp:
            return False
        box = self.store.faces(ref)[k].box
        iou = iou_matrix(np.array([self._anchor_box]), np.array([box]))[0, 0]
        return bool(iou >= self.store.track_options.iou_threshold)
