"""What processing each buffered frame produced, per ring slot: decode status, detected faces, one
face crop and its embedding with the key of the neutral face it was encoded against.

``FrameStore`` spans exactly the ring's time (one entry per slot, tagged with the ring index that
wrote it). Storage is preallocated (``np.zeros``: pages are committed only when used). Crops are
kept in the bundle's channel order, and none at all when nothing is encoded (``encode=False``:
faces are detected, tracked and counted only). Not thread-safe: the scheduler serialises its users
(the worker inside a unit, or a turn it granted the store).
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass
from typing import Callable, Hashable, Optional

import numpy as np

from ugotme.runtime.vision.active_speaker import SpeakerTrack, TrackOptions, choose_active
from ugotme.runtime.errors import FrameDecodeError, UGotMeError
from ugotme.runtime.vision.face_encoder import FaceEncoder
from ugotme.runtime.vision.face_preprocess import FacePreprocessor, NeutralNormaliser
from ugotme.runtime.frames.decode import DecodedFrame, decode_frame
from ugotme.runtime.vision.mtcnn import FaceDetector
from ugotme.runtime.results import FaceBox
from ugotme.runtime.frames.ring import FrameRef, FrameRing

log = logging.getLogger(__name__)

__all__ = ["FrameStatus", "FrameStore", "NeutralFaceError", "Processed", "VisionCounters"]

Detect = Callable[[DecodedFrame], list[FaceBox]]


class NeutralFaceError(UGotMeError, ValueError):
    """A neutral face image to register holds no usable face."""


class FrameStatus(enum.IntEnum):
    """What became of a slot's frame."""

    EMPTY = 0
    OK = 1
    DECODE_ERROR = 2
    STRIDED = 3
    DROPPED = 4


@dataclass
class VisionCounters:
    """Frame and face counts since start-up (owned by the FrameStore)."""

    frames_decoded: int = 0
    decode_errors: int = 0
    frames_overwritten: int = 0  # overwritten in the ring before or while being processed
    frames_strided: int = 0  # skipped, never used: by the worker's backlog rule or at a turn's end
    frames_strided_turn_end: int = 0  # ... of them, the ended utterance's frames its turn's tail left out
    faces_found: int = 0  # processed frames with at least one speaker candidate


@dataclass(frozen=True)
class Processed:
    """The outcome of processing one frame: its status, the face the track picked (None: none)
    and whether that face's crop is now stored."""

    status: FrameStatus
    pick: Optional[int] = None
    cropped: bool = False


class FrameStore:
    """Per-slot vision facts of one ring (see the module docstring)."""

    def __init__(self, ring: FrameRing, detector: FaceDetector, preprocessor: FacePreprocessor,
                 encoder: Optional[FaceEncoder], track_options: TrackOptions, normaliser: NeutralNormaliser,
                 encode: bool = True, face_dim: Optional[int] = None) -> None:
        """encoder: None only with ``encode=False`` (then ``face_dim`` gives the embedding size)."""
        if encoder is None and (encode or face_dim is None):
            raise ValueError("a FrameStore without a face encoder needs encode=False and face_dim")
        cap = ring.capacity
        size = preprocessor.size
        self.ring = ring
        self.detector = detector
        self.pre = preprocessor
        self.encoder = encoder
        self.track_options = track_options
        self.normaliser = normaliser
        self.encode = encode
        self.counters = VisionCounters()
        self._index = np.full(cap, -1, np.int64)
        self._status = np.zeros(cap, np.int8)
        self._width = np.zeros(cap, np.int64)
        self._height = np.zeros(cap, np.int64)
        self._faces: list[Optional[list[FaceBox]]] = [None] * cap
        self._crop_face = np.full(cap, -1, np.int64)  # face index whose crop is stored
        self._crops = np.zeros((cap if encode else 0, size, size, 3), np.uint8)
        self.dim = encoder.dim if encoder is not None else int(face_dim)  # type: ignore[arg-type]
        self._emb = np.zeros((cap, self.dim if encode else 0), np.float32)
        self._emb_key: list[Optional[Hashable]] = [None] * cap
        self._batch = np.zeros((encoder.max_batch if encode and encoder else 0, 3, size, size), np.float32)

    # --- reading the facts ----------------------------------------------------------------
    def has(self, ref: FrameRef) -> bool:
        """Whether ``ref``'s frame (this generation of its slot) was processed or marked."""
        return int(self._index[ref.slot]) == ref.index

    def status(self, ref: FrameRef) -> FrameStatus:
        """The frame's status (EMPTY when another frame's facts, or none, are in its slot)."""
        return FrameStatus(int(self._status[ref.slot])) if self.has(ref) else FrameStatus.EMPTY

    def faces(self, ref: FrameRef) -> list[FaceBox]:
        """The detected faces of a processed (OK) frame."""
        return self._faces[ref.slot] or []

    def width(self, ref: FrameRef) -> int:
        return int(self._width[ref.slot])

    def height(self, ref: FrameRef) -> int:
        return int(self._height[ref.slot])

    def has_crop(self, ref: FrameRef, k: int) -> bool:
        """Whether face k's crop is the one stored for the frame."""
        return int(self._crop_face[ref.slot]) == k

    def stored_face(self, slot: int) -> int:
        """The face index whose crop a slot holds (-1: none)."""
        return int(self._crop_face[slot])

    def has_any_crop(self, ref: FrameRef) -> bool:
        return self.has(ref) and self._status[ref.slot] == FrameStatus.OK and self._crop_face[ref.slot] >= 0

    def has_embedding(self, ref: FrameRef, key: Hashable) -> bool:
        """Whether the stored embedding was encoded for ``key`` (face and neutral)."""
        return self._emb_key[ref.slot] == key

    def embedding(self, ref: FrameRef) -> np.ndarray:
        return self._emb[ref.slot]

    # --- writing them ----------------------------------------------------------------------
    def count_overwritten(self, frames: int) -> None:
        """Frames the ring overwrote before the worker reached them."""
        self.counters.frames_overwritten += frames

    def mark_strided(self, ref: FrameRef, turn_end: bool = False) -> None:
        """Skip ``ref`` for good (counted); ``turn_end``: left out by a turn's bounded tail."""
        self._set_status(ref, FrameStatus.STRIDED)
        self.counters.frames_strided += 1
        self.counters.frames_strided_turn_end += int(turn_end)

    def _set_status(self, ref: FrameRef, status: FrameStatus) -> None:
        s = ref.slot
        self._index[s], self._status[s] = ref.index, status
        self._faces[s] = None
        self._crop_face[s] = -1
        self._emb_key[s] = None

    def decode(self, ref: FrameRef) -> Optional[DecodedFrame]:
        """The frame's pixels, or None (undecodable: recorded and counted; overwritten: counted)."""
        try:
            return decode_frame(self.ring.data(ref), ref.fmt, ref.width, ref.height, self.ring.max_pixels)
        except FrameDecodeError as exc:
            if self.ring.is_current(ref):
                log.debug("frame seq %d: %s", ref.seq, exc)
                self._set_status(ref, FrameStatus.DECODE_ERROR)
                self.counters.decode_errors += 1
            else:
                self.counters.frames_overwritten += 1
            return None

    def _crop_into(self, slot: int, image: np.ndarray, order: str, face: FaceBox) -> bool:
        if not self.encode:  # only whether it could be cropped (no pixels are kept)
            return self.box_inside(face.box, image.shape[1], image.shape[0])
        try:
            crop = self.pre.crop(image, face.box)
        except (UGotMeError, ValueError) as exc:  # box outside the frame
            log.debug("crop failed: %s", exc)
            return False
        self._crops[slot] = crop if order == self.pre.config.channel_order else crop[:, :, ::-1]
        return True

    def process(self, ref: FrameRef, track: Optional[SpeakerTrack], detect: Optional[Detect] = None) -> Processed:
        """Decode + detect one frame into its slot and crop the face ``track`` picks.

        detect: how to find faces (default: the whole frame). The slot is left untouched when the
        frame was overwritten while it was read.
        """
        if not self.ring.is_current(ref):
            self.counters.frames_overwritten += 1
            return Processed(FrameStatus.DROPPED)
        frame = self.decode(ref)
        if frame is None:
            return Processed(FrameStatus.DECODE_ERROR)
        s = ref.slot
        faces = detect(frame) if detect is not None else self.detector.detect(frame.image, frame.channel_order)
        pick = track.update(faces, frame.width) if track is not None else None
        cropped = pick is not None and self._crop_into(s, frame.image, frame.channel_order, faces[pick])
        if not self.ring.is_current(ref):  # overwritten while we read it: discard everything
            self.counters.frames_overwritten += 1
            return Processed(FrameStatus.DROPPED)
        self._index[s], self._status[s], self._width[s] = ref.index, FrameStatus.OK, frame.width
        self._height[s] = frame.image.shape[0]
        self._faces[s] = faces
        self._crop_face[s] = pick if cropped else -1
        self._emb_key[s] = None
        self.counters.frames_decoded += 1
        if any(f.score >= self.track_options.min_confidence for f in faces):
            self.counters.faces_found += 1
        return Processed(FrameStatus.OK, pick, cropped)

    def recrop(self, ref: FrameRef, k: int) -> bool:
        """Crop face k of a processed frame again (another face's crop was stored)."""
        frame = self.decode(ref)
        if frame is None:
            return False
        ok = self._crop_into(ref.slot, frame.image, frame.channel_order, self._faces[ref.slot][k])
        if not self.ring.is_current(ref):
            return False
        self._crop_face[ref.slot] = k if ok else -1
        self._emb_key[ref.slot] = None
        return ok

    def preprocess_crop(self, slot: int, out: np.ndarray) -> None:
        """A slot's stored crop as a face-encoder input (3, S, S) float32, written into ``out``."""
        s = self.pre.size
        self.pre.preprocess(self._crops[slot], (0, 0, s, s), self.pre.config.channel_order, out=out)

    def key(self, neutral_key: Hashable, k: int) -> Hashable:
        """The embedding key of face k against a neutral (the neutral does not matter for "none")."""
        return ("none", k) if self.normaliser.mode == "none" else (neutral_key, k)

    def encode_slots(self, slots: list[int], keys: list[Hashable], neutral: np.ndarray, threads: int = 1) -> None:
        """Encode the stored crops of ``slots`` against ``neutral`` (3, S, S) float32.
        threads: 2 runs the encoder on both cores (a turn's tail; FaceEncoder.encode)."""
        self.normaliser.reset(neutral)
        faces = self._batch if len(slots) <= len(self._batch) else np.empty(
            (len(slots), *self._batch.shape[1:]), np.float32)
        faces = faces[:len(slots)]
        for j, slot in enumerate(slots):
            self.preprocess_crop(slot, faces[j])
        emb = self.encoder.encode(self.normaliser.apply(faces, out=faces), threads=threads)  # type: ignore[union-attr]
        for j, slot in enumerate(slots):
            self._emb[slot] = emb[j]
            self._emb_key[slot] = keys[j]

    def close(self) -> None:
        """Stop the encoder's helper thread (if it was started)."""
        if self.encoder is not None:
            self.encoder.close()

    def croppable(self, ref: FrameRef, k: int) -> bool:
        """Whether face k of a processed frame lies (partly) inside the frame: what a crop needs,
        told from the box alone (no decode)."""
        return self.box_inside(self._faces[ref.slot][k].box, int(self._width[ref.slot]),
                               int(self._height[ref.slot]))

    def box_inside(self, box: tuple[float, float, float, float], width: int, height: int) -> bool:
        try:
            self.pre.window(box, width, height)
        except (UGotMeError, ValueError):
            return False
        return True

    def neutral_face(self, frame: DecodedFrame) -> np.ndarray:
        """A person's neutral face from one image: the centred confident face, preprocessed as the
        encoder's inputs are ((3, S, S) float32). Raises NeutralFaceError when no face qualifies."""
        faces = self.detector.detect(frame.image, frame.channel_order)
        k = choose_active(faces, frame.width, min_confidence=self.track_options.min_confidence,
                          min_size=self.track_options.min_size)
        if k is None:
            raise NeutralFaceError(f"no face above the thresholds in the neutral image ({len(faces)} detected)")
        return self.pre.preprocess(frame.image, faces[k].box, frame.channel_order)
