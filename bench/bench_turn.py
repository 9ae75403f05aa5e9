"""pytest-benchmark of the engine's turn path in-process (see bench/conftest.py).

Each round pushes one utterance of 1280x720 JPEG frames (4 s at 25 FPS = 100 frames), lets the
vision worker finish them (untimed), then times ``Engine.on_turn``: text encoder + fusion + policy
with the face embeddings already computed -- the turn path without the sockets. The socket round
trip while frames stream at 25 FPS is ``ugotme bench`` (its ``turn end -> command`` row).
"""

from __future__ import annotations

import itertools

import pytest

FPS = 25.0
UTTERANCE_S = 4.0


@pytest.fixture(scope="module")
def engine(bundle_dir):
    from ugotme.runtime.engine import Engine, EngineOptions

    with Engine.from_bundle(bundle_dir, EngineOptions()) as eng:
        yield eng


def test_turn_path_in_process(benchmark, engine, dialogue_text):
    from ugotme.bench.frames import jpeg_frames

    frames = jpeg_frames(1280, 720, 50)
    script = itertools.cycle([u for _, u in dialogue_text.turns()])
    clock = {"t": 1000.0, "seq": 0}

    def setup():
        start = clock["t"]
        n = int(UTTERANCE_S * FPS)
        for i in range(n):
            engine.push_frame(frames[i % len(frames)], start + i / FPS, clock["seq"])
            clock["seq"] += 1
        engine.wait_idle(timeout=120.0)
        clock["t"] = start + UTTERANCE_S
        return (next(script), start, start + UTTERANCE_S - 1e-3), {}

    benchmark.extra_info.update({"note": "100 buffered frames, worker finished before the turn"})
    result = benchmark.pedantic(lambda text, s, e: engine.on_turn(text, start=s, end=e), setup=setup,
                                rounds=10, warmup_rounds=1)
    assert result.emotion is not None  # the benchmark measured real answers, not errors
