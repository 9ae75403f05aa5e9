"""`ugotme infer`: run a recorded clip with timed dialogue turns through the Engine.

The turns file holds JSON lines ``{"text": ..., "start": s, "end": s, "speaker"?: ..., "from_robot"?:
bool, "person_id"?: ...}`` with times in seconds of the video's clock (frame i is at i / fps);
``duration`` may stand for ``start`` (start = end - duration); blank lines and ``#`` comments are
skipped (README: "Turns files"). The whole file is checked before the bundle loads: a malformed
line is refused naming FILE:LINE. Frames are fed in order (JPEG-encoded as the robot's camera sends
them, or raw bgr8), and each turn is answered once every frame up to its end has been fed, in order
of turn end (the input path `ugotme replay` shares). One JSON line per turn is printed to stdout:
the turn's result (a turn the engine refuses prints ``{"line": n, "error": ...}``).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Optional, TextIO

from ugotme import cli_args
from ugotme.turns_file import TurnsFileError, json_lines, rename_keys

from ugotme.runtime.feed import FeedItem, FrameInput, TurnInput, TurnOutcome, feed

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class InferOptions:
    bundle: Path
    video: Path
    turns: Path
    precision: str = "auto"
    frame_format: str = "jpeg"
    jpeg_quality: int = 90
    frame_selection: str = "first"
    worker: bool = True
    seed: Optional[int] = 0
    detect_max_side: Optional[int] = 640
    neutral_anchor: str = "window"


TURN_KEYS = frozenset({"text", "start", "end", "speaker", "from_robot", "person_id", "duration"})
ALIASES = {"at": "end", "robot": "from_robot"}  # the robot script's names for the same keys
ROBOT_ONLY = frozenset({"reset", "direction_deg", "partial"})  # what only `ugotme robot` plays


def read_turns(path: Path) -> list[tuple[int, dict[str, Any]]]:
    """(line number, turn dict) for every turn line, sorted by end time (stable). Raises
    TurnsFileError naming FILE:LINE for a line that is not a turn (text, end, and start or
    duration, as numbers), OSError for an unreadable file."""
    turns = []
    for n, obj in json_lines(path):
        where = f"{path}:{n}"
        item = rename_keys(obj, ALIASES, where)
        if set(item) & ROBOT_ONLY:
            raise TurnsFileError(f"{where}: {sorted(set(item) & ROBOT_ONLY)} are played by `ugotme robot` only")
        unknown = set(item) - TURN_KEYS
        if unknown:
            raise TurnsFileError(f"{where}: unknown keys {sorted(unknown)} (a turn has {sorted(TURN_KEYS)}; "
                                 "README: Turns files)")
        if not isinstance(item.get("text"), str):
            raise TurnsFileError(f"{where}: a turn needs 'text' (a string)")
        for key in ("end", "start", "duration"):
            value = item.get(key)
            if (key == "end" or value is not None) and (isinstance(value, bool)
                                                        or not isinstance(value, (int, float))):
                raise TurnsFileError(f"{where}: '{key}' must be a number of seconds, got {value!r}")
        if item.get("start") is None and item.get("duration") is None:
            raise TurnsFileError(f"{where}: a turn needs 'start' or 'duration' besides 'end'")
        turns.append((n, item))
    turns.sort(key=lambda t: float(t[1]["end"]))
    return turns


def video_items(cap: Any, fps: float, turns: list[tuple[int, dict[str, Any]]], raw: bool,
                jpeg_quality: int) -> Iterator[FeedItem]:
    """The video's frames (stamped i / fps) up to each turn's end, then the turn, in order of turn end."""
    import cv2

    frame_index = 0
    exhausted = False
    for n, item in turns:
        end = float(item["end"])
        while not exhausted and frame_index / fps <= end:
            ok, frame = cap.read()
            if not ok:
                exhausted = True
                break
            ts = frame_index / fps
            if raw:
                yield FrameInput(frame, ts, frame_index, "bgr8", frame.shape[1], frame.shape[0])
            else:
                ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
                yield FrameInput(buf, ts, frame_index)
            frame_index += 1
        yield TurnInput(item["text"], item.get("start"), end, speaker=item.get("speaker"),
                        from_robot=bool(item.get("from_robot", False)), duration=item.get("duration"),
                        person_id=item.get("person_id"), tag=n)


def run_infer(opts: InferOptions, out: Optional[TextIO] = None) -> int:
    """``out``: where the JSON lines go (None: sys.stdout at call time, not at import time)."""
    import cv2

    from ugotme.runtime.engine import Engine, EngineOptions

    out = out if out is not None else sys.stdout
    turns = read_turns(opts.turns)
    cap = cv2.VideoCapture(str(opts.video))
    if not cap.isOpened():
        raise ValueError(f"{opts.video}: cannot open the video")
    fps = cap.get(cv2.CAP_PROP_FPS) or 25.0
    width, height = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    engine_opts = EngineOptions.of(precision=opts.precision, frame_selection=opts.frame_selection,
                                worker=opts.worker, seed=opts.seed, detect_max_side=opts.detect_max_side,
                                vision_stride="off",  # offline: every frame, whatever the host's speed
                                neutral_anchor=opts.neutral_anchor,
                                max_frame_bytes=max(width * height * 3, 1 << 20))

    def write(outcome: TurnOutcome) -> None:
        record = (outcome.result.as_record() if outcome.result is not None
                  else {"line": outcome.turn.tag, "error": outcome.error})
        out.write(json.dumps(record) + "\n")
        out.flush()

    with Engine.from_bundle(opts.bundle, engine_opts) as engine:
        items = video_items(cap, fps, turns, opts.frame_format == "bgr8", opts.jpeg_quality)
        frames = feed(engine, items, write)
        log.info("fed %d frames at %.2f fps; %s", frames, fps, engine.stats())
    cap.release()
    return 0


def _run(args: argparse.Namespace) -> int:
    opts = InferOptions(bundle=args.bundle, video=args.video, turns=args.turns, precision=args.precision,
                        frame_format=args.frame_format, jpeg_quality=args.jpeg_quality,
                        frame_selection=args.frame_selection, worker=not args.no_worker, seed=args.seed,
                        detect_max_side=args.detect_max_side or None, neutral_anchor=args.neutral_anchor)
    try:
        return run_infer(opts)
    except BrokenPipeError:
        raise  # the command line ends quietly (`| head`)
    except (TurnsFileError, ValueError, OSError) as exc:
        log.error("%s", exc)
        return 2


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Add the `infer` subcommand."""
    p = sub.add_parser("infer", help="run a recorded video with timed turns; one JSON line per turn",
                       description=__doc__)
    p.add_argument("--bundle", type=cli_args.existing_dir, required=True,
                   help="bundle folder (manifest.json, graphs)")
    p.add_argument("--video", type=cli_args.existing_file, required=True, help="video file readable by OpenCV")
    p.add_argument("--turns", type=cli_args.existing_file, required=True,
                   help="turns file, JSON lines: text, start (or duration), end[, speaker, from_robot, person_id]")
    p.add_argument("--precision", choices=["auto", "fp32", "int8"], default="auto",
                   help="auto: int8 where the bundle kept it (passed its accuracy gate) and it passes its "
                        "self-check on this CPU, else fp32")
    p.add_argument("--frame-format", choices=["jpeg", "bgr8"], default="jpeg",
                   help="jpeg: re-encode frames as the robot's camera sends them; bgr8: raw (more memory)")
    p.add_argument("--jpeg-quality", type=cli_args.quality, default=90,
                   help="JPEG quality 1-100 of the re-encoded frames (--frame-format jpeg)")
    p.add_argument("--frame-selection", choices=["first", "uniform"], default="first",
                   help="which face frames of a long turn enter the model (first 100 as in training)")
    p.add_argument("--no-worker", action="store_true", help="do all vision work at the end of each turn")
    p.add_argument("--seed", type=int, default=0, help="expression variant choice")
    p.add_argument("--detect-max-side", type=cli_args.non_negative_int, default=640, metavar="PX",
                   help="run MTCNN on frames shrunk to this longer side, as the server does (0: full size, "
                        "as `ugotme detect` does unless told); crops use full frames")
    p.add_argument("--neutral-anchor", choices=["window", "segment"], default="window",
                   help="window: the turn's first face is the neutral one (as in training); segment: the "
                        "speaker's first face since the previous turn (faces encoded while streaming)")
    p.set_defaults(func=_run)
