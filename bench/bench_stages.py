"""pytest-benchmark versions of the per-stage rows of ``ugotme bench`` (see bench/conftest.py).

Nothing runs at import; every benchmark needs ``--bundle DIR``. Torch rows skip without torch.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from ugotme.bench.frames import SIZES
from ugotme.runtime.bundle.manifest import ROLE_FACE, ROLE_FUSION, ROLE_TEXT

TEXT_LENGTHS = (64, 128, 256)
PRECISIONS = ("fp32", "int8")


def _need(stages, role: str, precision: str) -> None:
    if precision not in stages.precisions(role):
        pytest.skip(f"bundle has no {precision} {role}")


def _info(benchmark, stages, **kw) -> None:
    benchmark.extra_info.update({"bundle": stages.label, "threads": stages.options.threads, **kw})


@pytest.mark.parametrize("size", list(SIZES))
def test_jpeg_decode(benchmark, stages, stage_inputs, size):
    from ugotme.runtime.frames.decode import decode_frame

    frames = itertools.cycle(stage_inputs.jpegs[size])
    _info(benchmark, stages, size=size)
    benchmark(lambda: decode_frame(next(frames), "jpeg"))


@pytest.mark.parametrize("size", list(SIZES))
def test_mtcnn_ours(benchmark, stages, stage_inputs, size):
    det = stages.detector("fp32")
    images = itertools.cycle(stage_inputs.images_bgr[size])
    _info(benchmark, stages, size=size, impl="ours fp32, full resolution")
    benchmark(lambda: det.detect(next(images), "BGR"))


@pytest.mark.parametrize("size", list(SIZES))
def test_mtcnn_torch_eager(benchmark, stages, stage_inputs, bench_threads, size):
    pytest.importorskip("torch")
    from ugotme.bench.baseline import pin_torch_threads
    from ugotme.export.models.mtcnn_torch import TorchMTCNN

    pin_torch_threads(bench_threads)
    mtcnn = TorchMTCNN(config=stages.manifest.detector)
    images = itertools.cycle([np.ascontiguousarray(im[:, :, ::-1]) for im in stage_inputs.images_bgr[size]])
    _info(benchmark, stages, size=size, impl="TorchMTCNN eager")
    benchmark(lambda: mtcnn.detect(next(images)))


@pytest.mark.parametrize("precision", PRECISIONS)
@pytest.mark.parametrize("batch", [1, 8])
def test_face_encoder(benchmark, stages, stage_inputs, precision, batch):
    from ugotme.runtime.vision.face_encoder import FaceEncoder

    _need(stages, ROLE_FACE, precision)
    enc = FaceEncoder(stages.session(ROLE_FACE, precision), stages.manifest.graphs[ROLE_FACE], max_batch=64)
    faces = np.ascontiguousarray(stage_inputs.faces[:batch])
    _info(benchmark, stages, precision=precision, batch=batch, note="time per batch (divide by batch)")
    benchmark(lambda: enc.encode(faces))


@pytest.mark.parametrize("precision", PRECISIONS)
@pytest.mark.parametrize("tokens", TEXT_LENGTHS)
def test_text_encoder(benchmark, stages, stage_inputs, precision, tokens):
    from ugotme.bench.dialogue import tokens_of_length
    from ugotme.runtime.text.encoder import TextEncoder

    _need(stages, ROLE_TEXT, precision)
    if tokens > stages.manifest.text.max_tokens:
        pytest.skip(f"bundle's max_tokens is {stages.manifest.text.max_tokens}")
    enc = TextEncoder(stages.session(ROLE_TEXT, precision), stages.manifest.graphs[ROLE_TEXT],
                      stages.manifest.text)
    ids = tokens_of_length(stages.tokenizer, stage_inputs.text, tokens)
    mask = np.ones_like(ids)
    _info(benchmark, stages, precision=precision, tokens=tokens)
    benchmark(lambda: enc.encode(ids, mask))


@pytest.mark.parametrize("precision", PRECISIONS)
def test_fusion(benchmark, stages, stage_inputs, precision):
    from ugotme.runtime.vision.face_encoder import FaceEncoder
    from ugotme.runtime.turn.fusion import Fusion, pad_faces
    from ugotme.runtime.text.prompt import pad_batch
    from ugotme.runtime.text.encoder import TextEncoder

    _need(stages, ROLE_FUSION, precision)
    m = stages.manifest
    tokens = min(m.text.max_tokens, m.fusion.text_tokens)
    ids = stages.prompt_ids(stage_inputs.text)[-tokens:]
    ids2, mask2 = pad_batch([ids], tokens if m.fusion.padding == "exact" else None, m.text.pad_id)
    states = TextEncoder(stages.session(ROLE_TEXT, "fp32"), m.graphs[ROLE_TEXT], m.text).encode(ids2, mask2)
    frames = min(m.fusion.max_frames, m.face.max_frames)
    faces = stage_inputs.faces[np.arange(frames) % len(stage_inputs.faces)]
    emb = FaceEncoder(stages.session(ROLE_FACE, "fp32"), m.graphs[ROLE_FACE], max_batch=16).encode(faces)
    face_emb, face_mask = pad_faces(emb, m.fusion)
    fusion = Fusion(stages.session(ROLE_FUSION, precision), m.graphs[ROLE_FUSION], m.fusion)
    _info(benchmark, stages, precision=precision, tokens=int(ids2.shape[1]), frames=int(face_emb.shape[1]))
    benchmark(lambda: fusion.logits(states, mask2, face_emb, face_mask))


def test_policy(benchmark, stages):
    from ugotme.runtime.turn.policy import ExpressionPolicy

    policy = ExpressionPolicy(seed=0)
    _info(benchmark, stages)
    benchmark(lambda: policy.choose("joy"))
