"""Real face sets for the face encoder (several people, disjoint fit/gate sets) and BatchNorm
statistics re-estimated on them: a random InceptionResnetV1 stops mapping every face to one vector,
and its int8 variant is then judged by the real-faces gate."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("skimage")
if importlib.util.find_spec("facenet_pytorch") is None:
    pytest.skip("facenet-pytorch wheel not installed (MTCNN weights)", allow_module_level=True)

from ugotme.export.graphs.face_calibration import (JITTER_CROPS, LFW_FACES, LFW_FIT,  # noqa: E402
                                            embedding_spread, face_inputs, reestimate_batchnorm)
from ugotme.export.models.inception_resnet_v1 import InceptionResnetV1  # noqa: E402
from ugotme.runtime.bundle.manifest import FacePreprocess  # noqa: E402


@pytest.fixture(scope="module")
def sets():
    return {"fit": face_inputs("fit"), "gate": face_inputs("gate")}


def _embed(model, x):
    with torch.no_grad():
        return model(torch.from_numpy(np.ascontiguousarray(x))).numpy()


def test_face_sets_hold_crops_and_deltas_of_different_people(sets):
    people = {"fit": 1 + LFW_FIT, "gate": 1 + LFW_FACES - LFW_FIT}
    for which, x in sets.items():
        crops = JITTER_CROPS + 2 * (people[which] - 1)
        assert x.shape == (crops + crops - people[which], 3, 160, 160) and x.dtype == np.float32
        assert -1.0 <= x[:crops].min() and x[:crops].max() < 1.0  # crops: (x - 127.5) / 128
        np.testing.assert_array_equal(x[crops], x[1] - x[0])  # first delta: photo crop 1 vs crop 0
    # disjoint: no gate input equals a fit input
    fit = sets["fit"].reshape(len(sets["fit"]), -1)[:, ::97]
    gate = sets["gate"].reshape(len(sets["gate"]), -1)[:, ::97]
    assert np.abs(fit[:, None] - gate[None]).max(-1).min() > 0.05
    plain = face_inputs("gate", FacePreprocess(neutral_normalisation="none"))
    assert len(plain) == JITTER_CROPS + 2 * (people["gate"] - 1)
    with pytest.raises(ValueError):
        face_inputs("train")  # type: ignore[arg-type]


def test_batchnorm_reestimation_makes_a_random_encoder_respond_to_faces(sets):
    torch.manual_seed(0)
    model = InceptionResnetV1().eval()
    gate = sets["gate"][::4]
    before = embedding_spread(_embed(model, gate))
    conv_weight = model.conv2d_1a.conv.weight.detach().clone()
    n = reestimate_batchnorm(model, sets["fit"][::2])
    after = embedding_spread(_embed(model, gate))
    assert n == sum(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in model.modules())
    assert before < 0.05 < 0.5 < after  # degenerate before (all faces ~ one vector), not after
    assert not model.training and all(not m.training for m in model.modules())
    assert model.last_bn.momentum == 0.1 and float(model.conv2d_1a.bn.running_var.mean()) != 1.0
    torch.testing.assert_close(model.conv2d_1a.conv.weight, conv_weight)  # weights untouched
    with pytest.raises(Exception):
        reestimate_batchnorm(model, sets["fit"][:1])


def test_int8_of_the_reestimated_encoder_is_judged_on_real_faces(default_bundle):
    """The default bundle's face encoder is this very encoder (seed 0, BatchNorm re-estimated on the
    fit set, exported with int8): its int8 variant was judged by the real-faces gate, and carries a
    self-check sample of the gate's faces."""
    from ugotme.export.graphs.vision import FACE_INT8_RECIPES
    from ugotme.runtime.bundle.manifest import ROLE_FACE, Manifest

    spec = Manifest.load(default_bundle).graphs[ROLE_FACE]
    assert "BatchNorm" in spec.weights_source or "BatchNorm" in spec.notes
    # the real-faces gate decides; on this encoder a recipe passes (figures in docs/BENCHMARKS.md)
    assert spec.int8_status == "kept", spec.int8_status
    gates = spec.files["int8"].gates
    assert [g.metric for g in gates] == ["cosine_min", "max_abs_diff", "deviation_over_spread"]
    assert all(g.passed for g in gates) and "cameraman" in gates[0].inputs
    assert any(recipe in spec.notes for recipe, _, _ in FACE_INT8_RECIPES)
    check = spec.files["int8"].self_check
    assert check is not None and [g.metric for g in check.gates] == ["cosine_min", "max_abs_diff"]
    assert all(g.passed for g in check.gates) and (default_bundle / spec.files["int8"].file).exists()


def test_a_rejected_recipe_falls_through_to_the_next(default_bundle):
    """The default bundle's export is the case: on this encoder the first recipe (every convolution
    int8) fails the real-faces gate (docs/BENCHMARKS.md: cosine 0.9465) and the second is kept. The
    recipes are tried in order and the first kept ends the search, so a kept second recipe means the
    first was tried, rejected and the search went on (the rejected file's removal:
    test_vision_export.py::test_keep_or_reject_deletes_a_failing_int8_file). Each recipe's kept-float
    prefixes name nodes of the exported graph (what the quantizer excludes by)."""
    import onnx

    from ugotme.export.graphs.vision import FACE_INT8_RECIPES
    from ugotme.runtime.bundle.manifest import ROLE_FACE, Manifest

    spec = Manifest.load(default_bundle).graphs[ROLE_FACE]
    (first, _, _), (second, _, _) = FACE_INT8_RECIPES[:2]
    assert spec.int8_status == "kept", spec.int8_status  # its gates: the test above
    assert second in spec.notes and first not in spec.notes, spec.notes
    graph = onnx.load(str(default_bundle / spec.files["fp32"].file), load_external_data=False).graph
    names = [n.name for n in graph.node]
    for recipe, prefixes, _ in FACE_INT8_RECIPES:
        for prefix in prefixes:
            assert any(name.startswith(prefix) for name in names), (recipe, prefix)
