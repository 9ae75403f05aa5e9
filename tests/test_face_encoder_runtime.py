"""The face encoder wrapper (runtime/vision/face_encoder.py): chunked batches and the yield point the
vision worker parks at for a turn before each chunk (no torch: the stub bundle's encoder)."""

from __future__ import annotations

import numpy as np
import pytest

from stubs.make_stub_bundle import make_stub_bundle
from ugotme.runtime.bundle.loader import open_graphs
from ugotme.runtime.vision.face_encoder import FaceEncoder
from ugotme.runtime.bundle.manifest import ROLE_FACE


class _Yield(Exception):
    pass


class At:
    """A yield point that records its calls (and raises _Yield when told to)."""

    def __init__(self) -> None:
        self.calls: list[bool] = []
        self.stop = False

    def pause_here(self, in_encode: bool) -> None:
        if self.stop:
            raise _Yield
        self.calls.append(in_encode)

    def hurried(self) -> bool:
        return False


@pytest.fixture(scope="module")
def at() -> At:
    return At()


@pytest.fixture(scope="module")
def encoder(tmp_path_factory, at):
    bundle = open_graphs(make_stub_bundle(tmp_path_factory.mktemp("face-stub")), [ROLE_FACE])
    return FaceEncoder(bundle.sessions[ROLE_FACE], bundle.manifest.graphs[ROLE_FACE], max_batch=4, yield_point=at)


def test_a_yield_point_before_each_chunk_and_a_stop_leaves_the_encoder_usable(encoder, at):
    faces = np.random.default_rng(0).uniform(-1, 1, (10, *encoder.face_shape)).astype(np.float32)
    whole = encoder.session.run([encoder.output], {encoder.input: faces})[0]
    at.calls.clear()
    np.testing.assert_allclose(encoder.encode(faces), whole, atol=1e-6)  # chunks of 4, 4, 2
    assert at.calls == [True] * 3  # before each of the three chunks
    at.calls.clear()
    encoder.encode(faces[:4])  # one chunk
    assert at.calls == [True]
    at.stop = True
    try:
        with pytest.raises(_Yield):
            encoder.encode(faces)
    finally:
        at.stop = False
    np.testing.assert_allclose(encoder.encode(faces), whole, atol=1e-6)
