"""The part of ``ugotme.runtime.engine.Engine`` the server relies on, as a typing.Protocol, so the
server (and its tests, with a fake engine) depend on the API, not on the implementation."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Optional, Protocol, Union

from ugotme.runtime.bundle.manifest import Manifest
from ugotme.runtime.results import TurnResult

Buffer = Union[bytes, bytearray, memoryview]


class EngineLike(Protocol):
    """Thread use by the server: ``push_frame`` from the frame receiver thread only; ``on_turn``
    and ``reset`` from the turn worker thread only; ``stats`` and the properties from any thread."""

    def push_frame(self, data: Buffer, timestamp: float, seq: int, fmt: str = "jpeg",
                   width: Optional[int] = None, height: Optional[int] = None) -> None:
        """Store one frame. ``data`` may be a memoryview over the received message (the engine
        copies what it keeps). Raises FrameDecodeError for a raw frame of the wrong size or an
        unknown format."""

    def on_turn(self, text: str, start: Optional[float], end: float, speaker: Optional[str] = None,
                from_robot: bool = False, duration: Optional[float] = None,
                person_id: Optional[str] = None) -> TurnResult:
        """Answer one turn; raises TurnError for an invalid turn."""

    def begin_utterance(self, start: float, person_id: Optional[str] = None) -> None:
        """A human utterance started at ``start`` (a hint; cheap, never blocks on inference).
        Called from the socket thread."""

    def on_partial(self, text: str, speaker: Optional[str] = None) -> None:
        """An interim transcript (speculation; returns at once). Called from the socket thread.
        Raises TurnError for invalid text."""

    def add_vision_listener(self, listener: Callable[[Any], None]) -> None:
        """Call ``listener`` (on the engine's vision thread; it must only store the value) with
        each processed frame's vision facts."""

    def reset(self) -> None:
        """Start a new dialogue."""

    def stats(self) -> Any:
        """A dataclass of counters (frames_received, frames_decoded, decode_errors, ...)."""

    def close(self) -> None:
        """Release sessions and worker threads."""

    @property
    def bundle_version(self) -> str: ...

    @property
    def untrained_components(self) -> list[str]: ...

    @property
    def int8_fallbacks(self) -> list[str]:
        """Graph roles whose int8 file failed its self-check on this CPU (fp32 runs instead)."""
        ...

    @property
    def loaded_graphs(self) -> list[str]:
        """The graph roles with a session (the face encoder is left out when its faces are unused)."""
        ...

    @property
    def manifest(self) -> Optional[Manifest]:
        """The bundle's manifest (None: an engine without one, e.g. a test double)."""
        ...


def load_engine(bundle: Path, options: Any = None) -> EngineLike:
    """Build the runtime Engine from a bundle folder (imported here so the server module itself
    does not load onnxruntime until a real engine is wanted)."""
    from ugotme.runtime.engine import Engine

    return Engine.from_bundle(bundle, options)
