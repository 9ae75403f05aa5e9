"""Which detected face is the active speaker, and keeping that choice across an utterance.

The paper's rule (DESIGN.md section 1): the robot turns its head toward the sound, so the
speaker is the face centred along the image x-axis. Done right here (the reference server
computed that distance but then kept the highest-confidence face, with no thresholds):

* candidates are faces with score >= ``FacePreprocess.min_confidence`` and a shorter box side
  >= ``FacePreprocess.min_size`` pixels (small or doubtful faces are never the speaker);
* the active face is the candidate whose box centre is nearest the image's x-centre (ties: the
  higher score, then the lower index), whatever its size or confidence relative to the others.

:class:`SpeakerTrack` keeps one utterance's face sequence on one person: the first frame with a
candidate picks by the x-centre rule; every later frame picks the candidate with the highest IoU
with the last kept box, if that IoU >= ``iou_threshold`` (the speaker moving a little keeps a
high IoU, a passer-by crossing elsewhere in the frame has none). When no candidate matches, the
frame gets no face (None) and the track counts it as lost; only after more than
``max_lost_frames`` consecutive lost frames does the track give up and re-pick by the x-centre
rule (the default, 12 frames, is about half a second at 25 FPS: long enough to ride out a
missed detection or a distractor passing in front, short enough to follow a real change of
speaker within one turn). Call :meth:`SpeakerTrack.reset` at every new utterance.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from ugotme.runtime.vision.boxes import iou_matrix
from ugotme.runtime.bundle.manifest import FacePreprocess
from ugotme.runtime.results import FaceBox

log = logging.getLogger(__name__)


def candidate_indices(faces: Sequence[FaceBox], min_confidence: float = FacePreprocess.min_confidence,
                      min_size: float = FacePreprocess.min_size) -> list[int]:
    """Indices of faces that may be the speaker (score and shorter-side thresholds)."""
    out = []
    for i, f in enumerate(faces):
        x1, y1, x2, y2 = f.box
        if f.score >= min_confidence and min(x2 - x1, y2 - y1) >= min_size:
            out.append(i)
    return out


def choose_active(faces: Sequence[FaceBox], width: int, *,
                  min_confidence: float = FacePreprocess.min_confidence,
                  min_size: float = FacePreprocess.min_size) -> Optional[int]:
    """Index of the candidate face whose box centre is nearest the x-centre of an image
    ``width`` pixels wide; None when no face passes the thresholds."""
    if width <= 0:
        raise ValueError(f"image width must be positive, got {width}")
    cands = candidate_indices(faces, min_confidence, min_size)
    if not cands:
        return None
    centre = width / 2.0
    return min(cands, key=lambda i: (abs((faces[i].box[0] + faces[i].box[2]) / 2.0 - centre),
                                     -faces[i].score, i))


@dataclass(frozen=True)
class TrackOptions:
    """Tracking thresholds (see the module docstring)."""

    iou_threshold: float = 0.3
    max_lost_frames: int = 12
    min_confidence: float = FacePreprocess.min_confidence
    min_size: float = FacePreprocess.min_size

    def __post_init__(self) -> None:
        if not 0.0 < self.iou_threshold <= 1.0:
            raise ValueError(f"iou_threshold must be in (0, 1], got {self.iou_threshold}")
        if self.max_lost_frames < 0:
            raise ValueError(f"max_lost_frames must be >= 0, got {self.max_lost_frames}")

    @classmethod
    def from_config(cls, face: FacePreprocess, **overrides: float) -> "TrackOptions":
        """Thresholds from a bundle's FacePreprocess (plus any overrides)."""
        return cls(**{"min_confidence": face.min_confidence, "min_size": face.min_size, **overrides})


class SpeakerTrack:
    """The active speaker of one utterance, frame after frame. Not thread-safe (one per worker)."""

    def __init__(self, options: TrackOptions = TrackOptions()) -> None:
        self.options = options
        self.box: Optional[tuple[float, float, float, float]] = None  # last kept box
        self.lost_frames = 0  # consecutive frames without a match
        self.switches = 0  # re-acquisitions after a lost track (0 for a steady utterance)

    def reset(self) -> None:
        """Start a new utterance: forget the tracked person."""
        self.box = None
        self.lost_frames = 0
        self.switches = 0

    def update(self, faces: Sequence[FaceBox], width: int) -> Optional[int]:
        """Index into ``faces`` of this frame's speaker face, or None (no face for this frame)."""
        opt = self.options
        if self.box is None:
            return self._acquire(faces, width)
        cands = candidate_indices(faces, opt.min_confidence, opt.min_size)
        if cands:
            ious = iou_matrix(np.array([self.box]), np.array([faces[i].box for i in cands]))[0]
            best = int(np.argmax(ious))
            if ious[best] >= opt.iou_threshold:
                self.box = tuple(faces[cands[best]].box)
                self.lost_frames = 0
                return cands[best]
        self.lost_frames += 1
        if self.lost_frames > opt.max_lost_frames:
            log.debug("speaker track lost for %d frames: re-acquiring", self.lost_frames)
            picked = self._acquire(faces, width)
            if picked is not None:
                self.switches += 1
            return picked
        return None

    def _acquire(self, faces: Sequence[FaceBox], width: int) -> Optional[int]:
        opt = self.options
        picked = choose_active(faces, width, min_confidence=opt.min_confidence, min_size=opt.min_size)
        if picked is not None:
            self.box = tuple(faces[picked].box)
            self.lost_frames = 0
        return picked


__all__ = ["candidate_indices", "choose_active", "TrackOptions", "SpeakerTrack"]
