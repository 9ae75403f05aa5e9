"""The view's SSE events as plain data (names and fields: docs/PROTOCOL.md, "Operator view"), and
the live figures computed from the server's own counters between two snapshots."""

from __future__ import annotations

import base64
import os
import time
from dataclasses import asdict, dataclass
from typing import Any, Callable, Optional

import cv2
import numpy as np

from ugotme.frame_formats import FORMAT_JPEG, FORMAT_RGB8
from ugotme.runtime.errors import FrameDecodeError
from ugotme.runtime.frames.decode import decode_frame
from ugotme.runtime.vision.events import FrameVision

from ..observers import DialogueReset, FrameReceived, TurnAnswered
from .clients import ClientCounts
from .state import FramePick

__all__ = ["EVENT_HELLO", "EVENT_FRAME", "EVENT_TURN", "EVENT_RESET", "EVENT_FIGURES",
           "hello_data", "frame_data", "turn_data", "reset_data", "Figures", "jpeg_of"]

EVENT_HELLO = "hello"
EVENT_FRAME = "frame"
EVENT_TURN = "turn"
EVENT_RESET = "reset"
EVENT_FIGURES = "figures"

_RAW_JPEG_QUALITY = 85  # raw (bgr8/rgb8) frames are JPEG-encoded for the browser; JPEGs go as received


def hello_data(info: Any, max_fps: float) -> dict[str, Any]:
    """What the page needs first: the served bundle, its untrained components, the labels."""
    return {"server": getattr(info, "server", ""), "mode": getattr(info, "mode", ""),
            "bundle_version": getattr(info, "bundle_version", ""),
            "untrained_components": list(getattr(info, "untrained_components", []) or []),
            "labels": list(getattr(info, "labels", []) or []), "max_fps": max_fps}


def _vision_data(v: FrameVision) -> dict[str, Any]:
    return {"seq": v.seq, "stamp": v.timestamp, "status": v.status, "width": v.width, "height": v.height,
            "faces": [{"box": list(f.box), "score": f.score} for f in v.faces],
            "active": v.active, "focus": list(v.focus) if v.focus is not None else None}


def jpeg_of(frame: FrameReceived) -> Optional[bytes]:
    """The frame as JPEG bytes: as received for JPEG, encoded here for raw formats (None if not
    decodable: the engine refused it or it is damaged)."""
    if frame.fmt == FORMAT_JPEG:
        return frame.data
    try:
        image = decode_frame(frame.data, frame.fmt, frame.width, frame.height).image
    except FrameDecodeError:  # a frame the view cannot show is skipped, never fatal
        return None
    if frame.fmt == FORMAT_RGB8:
        image = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, _RAW_JPEG_QUALITY])
    return buf.tobytes() if ok else None


def frame_data(pick: FramePick) -> Optional[dict[str, Any]]:
    """A frame event: the JPEG (base64) with its header and the vision result drawn over it."""
    jpeg = jpeg_of(pick.frame)
    if jpeg is None:
        return None
    f = pick.frame
    return {"seq": f.seq, "stamp": f.timestamp, "received_at": f.received_at, "format": f.fmt,
            "reencoded": f.fmt != FORMAT_JPEG, "jpeg": base64.b64encode(jpeg).decode("ascii"),
            "vision": _vision_data(pick.vision) if pick.vision is not None else None,
            "whole": _vision_data(pick.whole) if pick.whole is not None else None}


def turn_data(t: TurnAnswered) -> dict[str, Any]:
    """A turn event: the request as asked and the engine's answer (``TurnResult.as_record()``)."""
    return {"text": t.text, "speaker": t.speaker, "from_robot": t.from_robot, "start": t.start, "end": t.end,
            "duration": t.duration, "person_id": t.person_id, "received_at": t.received_at,
            "answered_at": t.answered_at, "result": t.result.as_record()}


def reset_data(r: DialogueReset) -> dict[str, Any]:
    return {"at": r.at}


@dataclass
class _Sample:
    wall: float
    cpu: float
    received: int
    decoded: int
    strided: int
    dropped: int


class Figures:
    """Live figures from two snapshots of the server's counters (``stats``: ``Server.snapshot``)
    and this process's CPU time; owned by the publisher thread."""

    def __init__(self, stats: Callable[[], dict[str, Any]]) -> None:
        self._stats = stats
        self._last: Optional[_Sample] = None

    def _sample(self, snap: dict[str, Any]) -> _Sample:
        engine = snap.get("engine") or {}
        return _Sample(wall=time.monotonic(), cpu=time.process_time(),
                       received=int(snap.get("frames_received", 0)), decoded=int(snap.get("frames_decoded", 0)),
                       strided=int(engine.get("frames_strided", 0)),
                       dropped=int(snap.get("frames_dropped", 0)) + int(engine.get("frames_overwritten", 0)))

    def compute(self, clients: ClientCounts, frames_shown: int) -> Optional[dict[str, Any]]:
        """The figures since the previous call (None on the first: no interval yet)."""
        snap = self._stats()
        now, last = self._sample(snap), self._last
        self._last = now
        if last is None or now.wall <= last.wall:
            return None
        dt = now.wall - last.wall
        latency = snap.get("latency_ms") or {}
        return {
            "interval_s": dt,
            "per_s": {name: max(0, getattr(now, name) - getattr(last, name)) / dt
                      for name in ("received", "decoded", "strided", "dropped")},
            "totals": {"frames_received": now.received, "frames_decoded": now.decoded, "frames_strided": now.strided,
                       "frames_dropped": now.dropped, "turns_served": int(snap.get("turns_served", 0)),
                       "turns_failed": int(snap.get("turns_failed", 0))},
            "turn_latency_ms": {k: float(latency.get(k, 0.0)) for k in ("count", "p50", "p95")},
            "cpu_cores": (now.cpu - last.cpu) / dt,  # this process (server + view), all threads
            "load_1min": os.getloadavg()[0],
            "view": {**asdict(clients), "frames_shown": frames_shown},
        }
