"""The face encoder wrapper (runtime/vision/face_encoder.py): chunked batches and the checkpoint the
vision worker uses to yield to a turn before each chunk (no torch: the stub bundle's encoder)."""

from __future__ import annotations

import numpy as np
import pytest

from stubs.make_stub_bundle import make_stub_bundle
from ugotme.runtime.bundle.loader import open_graphs
from ugotme.runtime.vision.face_encoder import FaceEncoder
from ugotme.runtime.bundle.manifest import ROLE_FACE


class _Yield(Exception):
    pass


@pytest.fixture(scope="module")
def encoder(tmp_path_factory):
    bundle = open_graphs(make_stub_bundle(tmp_path_factory.mktemp("face-stub")), [ROLE_FACE])
    return FaceEncoder(bundle.sessions[ROLE_FACE], bundle.manifest.graphs[ROLE_FACE], max_batch=4)


def test_checkpoint_between_chunks_and_a_stop_leaves_the_encoder_usable(encoder):
    faces = np.random.default_rng(0).uniform(-1, 1, (10, *encoder.face_shape)).astype(np.float32)
    whole = encoder.session.run([encoder.output], {encoder.input: faces})[0]
    calls = []
    encoder.checkpoint = lambda: calls.append(1)
    try:
        np.testing.assert_allclose(encoder.encode(faces), whole, atol=1e-6)  # chunks of 4, 4, 2
        assert len(calls) == 3  # before each of the three chunks
        calls.clear()
        encoder.encode(faces[:4])  # one chunk
        assert len(calls) == 1

        def stop():
            raise _Yield
        encoder.checkpoint = stop
        with pytest.raises(_Yield):
            encoder.encode(faces)
    finally:
        encoder.checkpoint = lambda: None
    np.testing.assert_allclose(encoder.encode(faces), whole, atol=1e-6)
