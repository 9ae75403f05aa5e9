"""Our InceptionResnetV1: the reference checkpoint's ``vision_encoder.*`` layout, output contract,
and strict loading of a user's weight file."""

from __future__ import annotations

from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from ugotme.export.models.inception_resnet_v1 import (REFERENCE_CLASSES, InceptionResnetV1,  # noqa: E402
                                               WeightsFormatError, load_face_encoder_weights)

TSV = Path(__file__).resolve().parents[1] / ".." / "shared" / "reference" / "vl2e_reference_state_dict.tsv"
PREFIX = "vision_encoder."


def reference_rows() -> dict[str, tuple[tuple[int, ...], str]]:
    if not TSV.is_file():
        pytest.skip(f"{TSV} not present")
    rows = {}
    for line in TSV.read_text(encoding="utf-8").splitlines()[1:]:
        key, shape, dtype = line.split("\t")
        if key.startswith(PREFIX):
            rows[key[len(PREFIX):]] = (tuple(int(s) for s in shape.split(",") if s), dtype)
    return rows


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return InceptionResnetV1(num_classes=REFERENCE_CLASSES).eval()


def test_keys_and_shapes_equal_reference_tsv(model):
    ref = reference_rows()
    ours = model.state_dict()
    assert len(ref) == 716
    assert list(ours) == list(ref)  # same keys, same order
    for key, (shape, dtype) in ref.items():
        assert tuple(ours[key].shape) == shape, key
        assert str(ours[key].dtype).removeprefix("torch.") == dtype, key


def test_parameter_count_matches_design():
    n = sum(p.numel() for p in InceptionResnetV1().parameters())
    assert 23.4e6 < n < 23.6e6  # DESIGN.md: face encoder 23.5 M


def test_forward_contract(model):
    x = torch.rand(2, 3, 160, 160) * 2 - 1
    with torch.no_grad():
        y = model(x)
        y1 = model(x[:1])
    assert y.shape == (2, 512) and y.dtype == torch.float32
    torch.testing.assert_close(y.norm(dim=1), torch.ones(2))
    torch.testing.assert_close(y1, y[:1], atol=1e-5, rtol=0)  # eval mode: no batch coupling
    assert not torch.allclose(y[0], y[1])


def test_bn_eps_and_block_scales(model):
    assert model.conv2d_1a.bn.eps == 0.001 and model.last_bn.eps == 0.001
    assert model.last_linear.bias is None and model.last_linear.in_features == 1792
    assert [b.scale for b in model.repeat_1] == [0.17] * 5
    assert [b.scale for b in model.repeat_2] == [0.10] * 10
    assert [b.scale for b in model.repeat_3] == [0.20] * 5
    assert model.block8.scale == 1.0 and not model.block8.relu


def _perturbed(model):
    state = {k: v.clone() for k, v in model.state_dict().items()}
    for v in state.values():
        if v.is_floating_point():
            v.add_(0.01)
    return state


def test_load_user_weights_plain_and_wrapped(tmp_path, model):
    state = _perturbed(model)
    plain = tmp_path / "facenet_style.pt"
    torch.save(state, plain)  # with a logits layer, as facenet-pytorch's released files
    m = load_face_encoder_weights(InceptionResnetV1(), plain)  # logits dropped: model has none
    torch.testing.assert_close(m.last_linear.weight, state["last_linear.weight"])
    assert not m.training
    wrapped = tmp_path / "vl2e_style.pt"
    torch.save({"model": {PREFIX + k: v for k, v in state.items()} | {"classifier.weight": torch.zeros(7, 768)}},
               wrapped)
    m2 = load_face_encoder_weights(InceptionResnetV1(num_classes=REFERENCE_CLASSES), wrapped)
    torch.testing.assert_close(m2.logits.weight, state["logits.weight"])


def test_load_rejects_bad_files(tmp_path, model):
    with pytest.raises(WeightsFormatError, match="not found"):
        load_face_encoder_weights(InceptionResnetV1(), tmp_path / "missing.pt")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint")
    with pytest.raises(WeightsFormatError, match="cannot be read"):
        load_face_encoder_weights(InceptionResnetV1(), corrupt)
    state = {k: v for k, v in model.state_dict().items() if not k.startswith("logits.")}
    state.pop("last_bn.running_var")
    state["last_linear.weight"] = torch.zeros(512, 1000)
    state["extra.weight"] = torch.zeros(3)
    bad = tmp_path / "bad.pt"
    torch.save(state, bad)
    with pytest.raises(WeightsFormatError) as info:
        load_face_encoder_weights(InceptionResnetV1(), bad)
    msg = str(info.value)
    assert "last_bn.running_var" in msg and "extra.weight" in msg and "last_linear.weight (512, 1000)" in msg
