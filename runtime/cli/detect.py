"""`ugotme detect --bundle DIR IMAGE...`: run the bundle's MTCNN on image files.

Prints one JSON line per image to stdout::

  {"image": "a.jpg", "width": 1280, "height": 720, "ms": 41.2,
   "faces": [{"box": [x1, y1, x2, y2], "score": 0.9998, "landmarks": [[x, y], ... 5]}],
   "active": 0}

``faces`` are largest first; ``active`` is the index of the active speaker's face (the candidate
nearest the image x-centre, see active_speaker.py) or null; ``ms`` is the detection time alone
(not reading or decoding). Only the three MTCNN graphs of the bundle are opened (hash-checked and
checked against the manifest), so the text encoder is never loaded. A missing or unreadable image
is reported on stderr and skipped; the exit code is then 2 (0 when every image was processed).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, TextIO

import cv2
import numpy as np

from ugotme import cli_args

from ugotme.runtime.vision.active_speaker import choose_active
from ugotme.runtime.bundle.loader import BundleOptions, open_graphs
from ugotme.runtime.errors import FrameDecodeError, UGotMeError
from ugotme.runtime.frames.decode import BGR, FORMAT_JPEG, decode_frame
from ugotme.runtime.bundle.manifest import ROLE_ONET, ROLE_PNET, ROLE_RNET
from ugotme.runtime.vision.mtcnn import DetectorOptions, FaceDetector
from ugotme.runtime.results import FaceBox
from ugotme.runtime.bundle.sessions import SessionOptions

log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_FAILED = 2
MTCNN_ROLES = (ROLE_PNET, ROLE_RNET, ROLE_ONET)


@dataclass(frozen=True)
class DetectOptions:
    """Options of `ugotme detect`."""

    bundle: Path
    images: tuple[Path, ...]
    detect_max_side: Optional[int] = None
    threads: int = 2
    precision: str = "auto"


def read_image(path: Path) -> np.ndarray:
    """An image file -> (H, W, 3) uint8 BGR. JPEG goes through jpeg.decode_frame; other formats
    OpenCV reads (PNG, BMP, ...). Raises FrameDecodeError (or OSError for an unreadable file)."""
    data = Path(path).read_bytes()
    if not data:
        raise FrameDecodeError("empty file (0 bytes)")
    if data[:2] == b"\xff\xd8":
        return decode_frame(data, FORMAT_JPEG).image
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    except cv2.error as exc:
        raise FrameDecodeError(f"not an image OpenCV can read ({len(data)} bytes): {exc.msg}") from exc
    if image is None:
        raise FrameDecodeError(f"not an image OpenCV can read ({len(data)} bytes)")
    return image


def face_json(face: FaceBox) -> dict:
    return {"box": [round(v, 2) for v in face.box], "score": round(face.score, 6),
            "landmarks": [[round(x, 2), round(y, 2)] for x, y in face.landmarks]}


def run(options: DetectOptions, out: Optional[TextIO] = None, err: Optional[TextIO] = None) -> int:
    """Detect faces in every image of ``options``; JSON lines to ``out`` (default stdout),
    problems to ``err`` (default stderr). Returns the exit code."""
    out = out if out is not None else sys.stdout
    err = err if err is not None else sys.stderr
    session = SessionOptions(intra_op_threads=options.threads)
    try:
        bundle = open_graphs(options.bundle, MTCNN_ROLES,
                             BundleOptions(precision=options.precision, default_session=session))
        detector = FaceDetector.from_bundle(bundle, DetectorOptions(detect_max_side=options.detect_max_side))
    except (UGotMeError, ValueError, OSError) as exc:
        err.write(f"ugotme detect: cannot open bundle {options.bundle}: {exc}\n")
        return EXIT_FAILED
    failed = 0
    for path in options.images:
        try:
            image = read_image(path)
        except (OSError, FrameDecodeError) as exc:
            err.write(f"ugotme detect: {path}: cannot read image: {exc}\n")
            failed += 1
            continue
        start = time.perf_counter()
        faces = detector.detect(image, BGR)
        ms = (time.perf_counter() - start) * 1000.0
        width, height = image.shape[1], image.shape[0]
        record = {"image": str(path), "width": width, "height": height,
                  "faces": [face_json(f) for f in faces],
                  "active": choose_active(faces, width, min_confidence=bundle.manifest.face.min_confidence,
                                          min_size=bundle.manifest.face.min_size),
                  "ms": round(ms, 2)}
        out.write(json.dumps(record) + "\n")
        out.flush()
    if failed:
        err.write(f"ugotme detect: {failed} of {len(options.images)} images failed\n")
        return EXIT_FAILED
    return EXIT_OK


def _run_args(args: argparse.Namespace) -> int:
    return run(DetectOptions(bundle=Path(args.bundle), images=tuple(Path(p) for p in args.images),
                             detect_max_side=args.detect_max_side, threads=args.threads,
                             precision=args.precision))


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Add the `detect` subcommand."""
    p = sub.add_parser("detect", help="detect faces (MTCNN) in image files; one JSON line per image",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", type=cli_args.existing_dir, required=True,
                   help="bundle folder (only its MTCNN graphs are loaded)")
    p.add_argument("images", nargs="+", metavar="IMAGE", help="image files (JPEG, PNG, ...)")
    p.add_argument("--detect-max-side", type=cli_args.positive_int, default=None, metavar="PX",
                   help="detect on a copy shrunk to this longer side and map boxes back: faster "
                        "(about 2.7x at 640 for a 1280x720 frame) but the smallest face found grows "
                        "by the same factor (20 px -> 40 px); default: full resolution")
    p.add_argument("--threads", type=cli_args.positive_int, default=2,
                   help="onnxruntime intra-op threads per graph")
    p.add_argument("--precision", choices=("auto", "fp32", "int8"), default="auto",
                   help="graph precision: auto takes int8 where the bundle kept it and it passes its "
                        "self-check on this CPU (`ugotme check`)")
    p.set_defaults(func=_run_args)
