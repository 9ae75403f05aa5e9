"""How the Engine runs a bundle: ``EngineOptions`` (one line of meaning per option).

The measurements behind the defaults are in docs/BENCHMARKS.md ("Engine defaults").
"""

from __future__ import annotations

import math
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

from ugotme.runtime.bundle.loader import BundleOptions
from ugotme.runtime.frames.decode import DEFAULT_MAX_PIXELS
from ugotme.runtime.bundle.manifest import ROLE_FACE, ROLE_FUSION, ROLE_ONET, ROLE_PNET, ROLE_RNET, ROLE_TEXT, Manifest
from ugotme.runtime.frames.ring import DEFAULT_CAPACITY, DEFAULT_MAX_FRAME_BYTES
from ugotme.runtime.bundle.sessions import SessionOptions
from ugotme.runtime.vision.turn_faces import FrameSelection

__all__ = ["EngineOptions", "faces_fused", "VISION_ROLES", "TURN_ROLES"]

VISION_ROLES = (ROLE_PNET, ROLE_RNET, ROLE_ONET, ROLE_FACE)
TURN_ROLES = (ROLE_TEXT, ROLE_FUSION)

Precision = Literal["auto", "fp32", "int8"]
Stride = Literal["auto", "off"]
NeutralAnchor = Literal["window", "segment"]
Prompt = Literal["deployment", "training"]
UseFaces = Literal["auto", "always", "never"]


@dataclass(frozen=True)
class EngineOptions:
    """How the Engine runs a bundle (engine.py's docstring tells how the parts work together)."""

    precision: Precision = "auto"  # int8 where the bundle kept it ("auto"), or force one precision
    verify_hashes: bool = True  # check every bundle file's sha256 at start-up
    turn_threads: int = 2  # intra-op threads of the text encoder and fusion (they run with the worker paused)
    vision_threads: int = 1  # intra-op threads of MTCNN and the face encoder (the worker's one core)
    allow_spinning: bool = False  # onnxruntime spin-waiting (off: sessions share 2 cores)
    turn_spinning: bool = True  # turn sessions spin inside a run (the worker is parked) and stop at its end
    ring_capacity: int = DEFAULT_CAPACITY  # frames buffered (640 = 25.6 s at 25 FPS)
    max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES  # largest frame a ring slot holds
    max_frame_pixels: int = DEFAULT_MAX_PIXELS  # largest frame in pixels, checked before decoding (JPEG: header)
    detect_max_side: Optional[int] = 640  # MTCNN runs on a copy shrunk to this side; None: full size
    frame_selection: FrameSelection = "first"  # the first max_frames face frames (as in training) or uniform
    max_frames: Optional[int] = None  # face frames per turn; None: the manifest's
    context_turns: Optional[int] = None  # previous turns in the prompt; None: the manifest's
    policy_table: Optional[Path] = None  # JSON emotion -> animations table; None: the built-in one
    seed: Optional[int] = None  # the expression policy's random choice among variants
    vision_stride: Stride = "auto"  # "auto": stride frames under load and bound the turn-end tail; "off": exact
    stride_backlog: int = 8  # the worker strides when more frames than this wait
    tail_max_frames: int = 4  # unreached frames processed at a turn's end (rest counted as strided)
    tail_max_frames_with_faces: int = 0  # the same when the streamed frames already hold a speaker face
    tail_max_faces: Optional[int] = 4  # faces encoded at a turn's end when speculation cannot be reused
    hint_tolerance: float = 0.04  # s; a turn starting this near a hint is taken to start at the hint
    neutral_anchor: NeutralAnchor = "window"  # neutral: the window's first face (training) or the segment's
    encode_batch: int = 4  # face-encoder batch size
    worker: bool = True  # False: all vision work at the end of each turn (tests, ablation)
    focus_every: int = 10  # detect around the tracked speaker, the whole frame every n-th frame; 0/1: always whole
    focus_refine: bool = True  # focused frames: O-Net alone on the speaker's last box first, the region if it misses
    warm_up: bool = True  # run each turn session once at its largest shapes before the first turn
    track_iou: float = 0.3  # IoU that keeps a face on the speaker track
    track_max_lost: int = 12  # frames without the speaker before the track is dropped
    prompt: Prompt = "deployment"  # prompt template: without speaker names, or with them (training)
    use_faces: UseFaces = "auto"  # feed faces to the fusion only when the face encoder is trained ("auto")
    speculate: bool = True  # encode interim transcripts (on_partial) while the person speaks
    speculate_threads: int = 1  # intra-op threads of the speculation sessions (made on the first partial)

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for name in ("precision", "frame_selection", "vision_stride", "neutral_anchor", "prompt", "use_faces"):
            allowed = typing.get_args(hints[name])
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} {getattr(self, name)!r} not in {allowed}")
        if self.max_frame_bytes < 1 or self.max_frame_pixels < 1:
            raise ValueError(f"max_frame_bytes and max_frame_pixels must be >= 1, got "
                             f"{self.max_frame_bytes}, {self.max_frame_pixels}")
        if self.max_frames is not None and self.max_frames < 1:
            raise ValueError(f"max_frames must be >= 1, got {self.max_frames}")
        if isinstance(self.focus_every, bool) or not isinstance(self.focus_every, int) or self.focus_every < 0:
            raise ValueError(f"focus_every must be an int >= 0, got {self.focus_every!r}")
        if self.speculate_threads < 1:
            raise ValueError(f"speculate_threads must be >= 1, got {self.speculate_threads}")
        if self.stride_backlog < 1 or self.encode_batch < 1 or self.tail_max_frames < 0:
            raise ValueError("stride_backlog and encode_batch must be >= 1, tail_max_frames >= 0")
        if self.tail_max_frames_with_faces < 0:
            raise ValueError(f"tail_max_frames_with_faces must be >= 0, "
                             f"got {self.tail_max_frames_with_faces}")
        if self.tail_max_faces is not None and self.tail_max_faces < 1:
            raise ValueError(f"tail_max_faces must be >= 1 or None, got {self.tail_max_faces}")
        if not (math.isfinite(self.hint_tolerance) and self.hint_tolerance >= 0):
            raise ValueError(f"hint_tolerance must be a finite number >= 0, got {self.hint_tolerance}")

    @property
    def bounded_tail(self) -> bool:
        """Whether the turn-end tail is bounded (tail_max_*): the worker runs and may stride."""
        return self.worker and self.vision_stride == "auto"

    def bundle_options(self) -> BundleOptions:
        vision = SessionOptions(intra_op_threads=self.vision_threads, allow_spinning=self.allow_spinning)
        turn = SessionOptions(intra_op_threads=self.turn_threads, allow_spinning=self.allow_spinning,
                              spin_within_run=self.turn_spinning)
        sessions = {r: vision for r in VISION_ROLES} | {r: turn for r in TURN_ROLES}
        return BundleOptions(precision=self.precision, sessions=sessions, verify_hashes=self.verify_hashes)


def faces_fused(use_faces: str, manifest: Manifest) -> bool:
    """Whether a turn's face embeddings go into the fusion (EngineOptions.use_faces)."""
    return use_faces == "always" or (use_faces == "auto" and manifest.graphs[ROLE_FACE].trained)
