"""How the Engine runs a bundle: ``EngineOptions``, grouped by concern, one line of meaning per option.

The groups: ``sessions`` (precision, threads, spinning), ``vision`` (ring, decoding, detection,
the worker), ``turn`` (frames, prompt, faces, policy, hints), ``tail`` (the bounded work at a
turn's end) and ``speculation`` (interim transcripts). Command-line flags and recorded sessions
name options flat (``seed``, ``vision_stride``); ``EngineOptions.of`` and ``to_flat`` translate.
The measurements behind the defaults are in docs/BENCHMARKS.md ("Engine defaults").
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Optional

from ugotme.runtime.bundle.loader import BundleOptions
from ugotme.runtime.bundle.manifest import ROLE_FACE, ROLE_FUSION, ROLE_ONET, ROLE_PNET, ROLE_RNET, ROLE_TEXT, Manifest
from ugotme.runtime.bundle.sessions import SessionOptions
from ugotme.runtime.frames.decode import DEFAULT_MAX_PIXELS
from ugotme.runtime.frames.ring import DEFAULT_CAPACITY, DEFAULT_MAX_FRAME_BYTES
from ugotme.runtime.text.speculation import HoldMode
from ugotme.runtime.vision.turn_faces import FrameSelection

__all__ = ["EngineOptions", "SessionsOptions", "VisionOptions", "TurnOptions", "TailOptions", "SpeculationOptions",
           "faces_fused", "VISION_ROLES", "TURN_ROLES"]

VISION_ROLES = (ROLE_PNET, ROLE_RNET, ROLE_ONET, ROLE_FACE)
TURN_ROLES = (ROLE_TEXT, ROLE_FUSION)

Precision = Literal["auto", "fp32", "int8"]
Stride = Literal["auto", "off"]
NeutralAnchor = Literal["window", "segment"]
Prompt = Literal["deployment", "training"]
UseFaces = Literal["auto", "always", "never"]


def _check_choices(obj: object, names: tuple[str, ...]) -> None:
    hints = typing.get_type_hints(type(obj))
    for name in names:
        allowed = typing.get_args(hints[name])
        if getattr(obj, name) not in allowed:
            raise ValueError(f"{name} {getattr(obj, name)!r} not in {allowed}")


@dataclass(frozen=True)
class SessionsOptions:
    """The onnxruntime sessions: precision, threads and spinning."""

    precision: Precision = "auto"  # int8 where the bundle kept it and its self-check passes here, or one precision
    verify_hashes: bool = True  # check every bundle file's sha256 at start-up
    turn_threads: int = 2  # intra-op threads of the text encoder and fusion (they run with the worker parked)
    vision_threads: int = 1  # intra-op threads of MTCNN and the face encoder (the worker's one core)
    allow_spinning: bool = False  # onnxruntime spin-waiting (off: sessions share 2 cores)
    turn_spinning: bool = True  # turn sessions spin inside a run (the worker is parked) and stop at its end

    def __post_init__(self) -> None:
        _check_choices(self, ("precision",))


@dataclass(frozen=True)
class VisionOptions:
    """Frames in and the vision worker: the ring, decoding, detection, tracking, striding, encoding."""

    ring_capacity: int = DEFAULT_CAPACITY  # frames buffered (640 = 25.6 s at 25 FPS)
    max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES  # largest frame a ring slot holds
    max_frame_pixels: int = DEFAULT_MAX_PIXELS  # largest frame in pixels, checked before decoding (JPEG: header)
    detect_max_side: Optional[int] = 640  # MTCNN runs on a copy shrunk to this side; None: full size
    worker: bool = True  # False: all vision work at the end of each turn (tests, ablation)
    stride: Stride = "auto"  # "auto": stride frames under load and bound the turn-end tail; "off": exact
    stride_backlog: int = 8  # the worker strides when more frames than this wait
    encode_batch: int = 4  # face-encoder batch size
    focus_every: int = 10  # detect around the tracked speaker, the whole frame every n-th frame; 0/1: always whole
    focus_refine: bool = True  # focused frames: O-Net alone on the speaker's last box first, the region if it misses
    track_iou: float = 0.3  # IoU that keeps a face on the speaker track
    track_max_lost: int = 12  # frames without the speaker before the track is dropped

    def __post_init__(self) -> None:
        _check_choices(self, ("stride",))
        if self.max_frame_bytes < 1 or self.max_frame_pixels < 1:
            raise ValueError(f"max_frame_bytes and max_frame_pixels must be >= 1, got "
                             f"{self.max_frame_bytes}, {self.max_frame_pixels}")
        if isinstance(self.focus_every, bool) or not isinstance(self.focus_every, int) or self.focus_every < 0:
            raise ValueError(f"focus_every must be an int >= 0, got {self.focus_every!r}")
        if self.stride_backlog < 1 or self.encode_batch < 1:
            raise ValueError("stride_backlog and encode_batch must be >= 1")


@dataclass(frozen=True)
class TurnOptions:
    """A human turn: which frames, which prompt, whether faces reach the fusion, the expression."""

    frame_selection: FrameSelection = "first"  # the first max_frames face frames (as in training) or uniform
    max_frames: Optional[int] = None  # face frames per turn; None: the manifest's
    context_turns: Optional[int] = None  # previous turns in the prompt; None: the manifest's
    prompt: Prompt = "deployment"  # prompt template: without speaker names, or with them (training)
    use_faces: UseFaces = "auto"  # feed faces to the fusion only when the face encoder is trained ("auto")
    neutral_anchor: NeutralAnchor = "window"  # neutral: the window's first face (training) or the segment's
    hint_tolerance: float = 0.04  # s; a turn starting this near a hint is taken to start at the hint
    policy_table: Optional[Path] = None  # JSON emotion -> animations table; None: the built-in one
    seed: Optional[int] = None  # the expression policy's random choice among variants
    warm_up: bool = True  # run each turn session once at its largest shapes before the first turn

    def __post_init__(self) -> None:
        _check_choices(self, ("frame_selection", "neutral_anchor", "prompt", "use_faces"))
        if self.max_frames is not None and self.max_frames < 1:
            raise ValueError(f"max_frames must be >= 1, got {self.max_frames}")
        if not (math.isfinite(self.hint_tolerance) and self.hint_tolerance >= 0):
            raise ValueError(f"hint_tolerance must be a finite number >= 0, got {self.hint_tolerance}")


@dataclass(frozen=True)
class TailOptions:
    """The vision work left at a turn's end, bounded (with the worker on and striding "auto")."""

    max_frames: int = 4  # unreached frames processed at a turn's end (the rest counted as strided)
    max_frames_with_faces: int = 0  # the same when the streamed frames already hold a speaker face
    max_faces: Optional[int] = 4  # faces encoded at a turn's end when speculation cannot be reused

    def __post_init__(self) -> None:
        if self.max_frames < 0 or self.max_frames_with_faces < 0:
            raise ValueError(f"tail max_frames and max_frames_with_faces must be >= 0, got "
                             f"{self.max_frames}, {self.max_frames_with_faces}")
        if self.max_faces is not None and self.max_faces < 1:
            raise ValueError(f"tail max_faces must be >= 1 or None, got {self.max_faces}")


@dataclass(frozen=True)
class SpeculationOptions:
    """Interim transcripts (``on_partial``) encoded while the person speaks."""

    text: bool = True  # encode the newest partial's prompt speculatively
    threads: int = 1  # intra-op threads of its own text encoder (runs beside the worker; made on the first partial)
    hold: HoldMode = "auto"  # a run parks the worker; "auto": when, as measured here, it would end after the turn

    def __post_init__(self) -> None:
        _check_choices(self, ("hold",))
        if self.threads < 1:
            raise ValueError(f"speculation threads must be >= 1, got {self.threads}")


# flat name (command-line flags, recorded sessions) -> (group, field)
_FLAT: dict[str, tuple[str, str]] = {
    **{n: ("sessions", n) for n in ("precision", "verify_hashes", "turn_threads", "vision_threads",
                                    "allow_spinning", "turn_spinning")},
    **{n: ("vision", n) for n in ("ring_capacity", "max_frame_bytes", "max_frame_pixels", "detect_max_side",
                                  "worker", "stride_backlog", "encode_batch", "focus_every", "focus_refine",
                                  "track_iou", "track_max_lost")},
    "vision_stride": ("vision", "stride"),
    **{n: ("turn", n) for n in ("frame_selection", "max_frames", "context_turns", "prompt", "use_faces",
                                "neutral_anchor", "hint_tolerance", "policy_table", "seed", "warm_up")},
    "tail_max_frames": ("tail", "max_frames"),
    "tail_max_frames_with_faces": ("tail", "max_frames_with_faces"),
    "tail_max_faces": ("tail", "max_faces"),
    "speculate": ("speculation", "text"),
    "speculate_threads": ("speculation", "threads"),
    "speculate_hold": ("speculation", "hold"),
}


@dataclass(frozen=True)
class EngineOptions:
    """How the Engine runs a bundle (engine.py's docstring tells how the parts work together)."""

    sessions: SessionsOptions = field(default_factory=SessionsOptions)
    vision: VisionOptions = field(default_factory=VisionOptions)
    turn: TurnOptions = field(default_factory=TurnOptions)
    tail: TailOptions = field(default_factory=TailOptions)
    speculation: SpeculationOptions = field(default_factory=SpeculationOptions)

    @classmethod
    def of(cls, **flat: Any) -> "EngineOptions":
        """From flat names (``EngineOptions.of(seed=0, worker=False)``; ``flat_names()`` lists them)."""
        unknown = sorted(set(flat) - set(_FLAT))
        if unknown:
            raise TypeError(f"unknown engine option(s) {unknown}; known: {sorted(_FLAT)}")
        groups: dict[str, dict[str, Any]] = {}
        for name, value in flat.items():
            group, attr = _FLAT[name]
            groups.setdefault(group, {})[attr] = value
        base = cls()
        return cls(**{g: dataclasses.replace(getattr(base, g), **kw) for g, kw in groups.items()})

    def replace(self, **flat: Any) -> "EngineOptions":
        """A copy with some options changed, by flat name."""
        return EngineOptions.of(**{**self.to_flat(), **flat})

    @staticmethod
    def flat_names() -> frozenset[str]:
        return frozenset(_FLAT)

    def to_flat(self) -> dict[str, Any]:
        """Every option by its flat name (what session.json records)."""
        return {name: getattr(getattr(self, group), attr) for name, (group, attr) in _FLAT.items()}

    @property
    def bounded_tail(self) -> bool:
        """Whether the turn-end tail is bounded (``tail``): the worker runs and may stride."""
        return self.vision.worker and self.vision.stride == "auto"

    def bundle_options(self) -> BundleOptions:
        s = self.sessions
        vision = SessionOptions(intra_op_threads=s.vision_threads, allow_spinning=s.allow_spinning)
        turn = SessionOptions(intra_op_threads=s.turn_threads, allow_spinning=s.allow_spinning,
                              spin_within_run=s.turn_spinning)
        sessions = {r: vision for r in VISION_ROLES} | {r: turn for r in TURN_ROLES}
        return BundleOptions(precision=s.precision, sessions=sessions, verify_hashes=s.verify_hashes)


def faces_fused(use_faces: str, manifest: Manifest) -> bool:
    """Whether a turn's face embeddings go into the fusion (TurnOptions.use_faces)."""
    return use_faces == "always" or (use_faces == "auto" and manifest.graphs[ROLE_FACE].trained)
