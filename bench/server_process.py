"""The server under test, as its own process: ``python -m ugotme.bench.server_process BUNDLE``.

It opens the bundle in a runtime Engine, serves it with the native protocol on 127.0.0.1 (free
ports), prints one JSON line to stdout -- ``{"frame_port", "turn_port", "pid", "threads": {name:
native thread id}}`` -- and serves until its stdin closes (the benchmark holds the pipe), so its
memory and CPU can be read from outside (``/proc/PID``) without the benchmark's own.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
from pathlib import Path
from typing import Any, Optional, Sequence

log = logging.getLogger(__name__)


def engine_option(text: str) -> tuple[str, Any]:
    """``NAME=VALUE`` -> (name, value): an EngineOptions flat name; VALUE as JSON (2, true, null)
    or else the string itself (auto)."""
    from ugotme.runtime.options import EngineOptions

    name, sep, raw = text.partition("=")
    if not sep or name not in EngineOptions.flat_names():
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME=VALUE with NAME one of "
                                         f"{', '.join(sorted(EngineOptions.flat_names()))}")
    try:
        return name, json.loads(raw)
    except ValueError:
        return name, raw


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ugotme.bench.server_process")
    parser.add_argument("bundle", type=Path)
    parser.add_argument("--precision", default="auto", choices=["auto", "fp32", "int8"])
    parser.add_argument("--turn-threads", type=int, default=2)
    parser.add_argument("--vision-threads", type=int, default=1)
    parser.add_argument("--use-faces", default="always", choices=["auto", "always", "never"],
                        help="EngineOptions.use_faces; 'always' so untrained bundles still run the whole "
                             "face path into the fusion (latency work)")
    parser.add_argument("--record", type=Path, default=None, help="record the sessions here (serve --record)")
    parser.add_argument("--record-frames", default="turns", choices=["all", "turns", "none"])
    parser.add_argument("--engine-option", action="append", default=[], type=engine_option, metavar="NAME=VALUE",
                        help="an EngineOptions field by its flat name, over the flags above (VALUE read as JSON, "
                             "else a string)")
    parser.add_argument("--log-level", default="WARNING")
    args = parser.parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level), stream=sys.stderr,
                        format="%(asctime)s server %(levelname)s %(name)s: %(message)s")

    import os

    from ugotme.runtime.engine import Engine, EngineOptions
    from ugotme.server.server import Server, ServerOptions

    flat = {"precision": args.precision, "turn_threads": args.turn_threads,
            "vision_threads": args.vision_threads, "use_faces": args.use_faces}
    engine = Engine.from_bundle(args.bundle, EngineOptions.of(**{**flat, **dict(args.engine_option)}))
    server_options = ServerOptions(host="127.0.0.1", frame_port=0, turn_port=0)
    observers = []
    recording = None
    if args.record is not None:
        from ugotme.server.recorder import RecordOptions, recorder_for

        recorder = recorder_for(engine, args.bundle, RecordOptions(args.record, frames=args.record_frames),
                                server_options)
        observers.append(recorder)
        recording = recorder.stats
    server = Server(engine, server_options, observers=observers, recording=recording).start()
    try:
        threads = {t.name: t.native_id for t in threading.enumerate() if t.native_id is not None}
        print(json.dumps({"frame_port": server.frame_port, "turn_port": server.turn_port,
                          "pid": os.getpid(), "threads": threads}), flush=True)
        sys.stdin.read()  # until the benchmark closes the pipe
    finally:
        server.stop()
        engine.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
