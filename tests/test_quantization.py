"""Dynamic int8 of MatMuls whose weight the exporter shares through Identity nodes (a module applied
twice): the folding lets the quantizer quantize both uses, and the result still computes the graph."""

from __future__ import annotations

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
pytest.importorskip("torch")

from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from ugotme.export.graphs.quantization import fold_initializer_identities, quantize_dynamic_int8  # noqa: E402
from ugotme.runtime.bundle.sessions import make_session  # noqa: E402


def _shared_weight_model(w: np.ndarray):
    """y = (x @ W) @ W', where the second use reads W through an Identity (as torch.onnx emits)."""
    nodes = [helper.make_node("MatMul", ["x", "W"], ["h"], name="first"),
             helper.make_node("Identity", ["W"], ["W_again"], name="share"),
             helper.make_node("MatMul", ["h", "W_again"], ["y"], name="second")]
    graph = helper.make_graph(nodes, "shared", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [4, 64])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [4, 64])],
                              [numpy_helper.from_array(w, "W")])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def _float_matmuls(model) -> list[str]:
    consts = {i.name for i in model.graph.initializer} | {n.output[0] for n in model.graph.node
                                                          if n.op_type == "Identity"}
    return [n.name for n in model.graph.node if n.op_type == "MatMul" and n.input[1] in consts]


def test_fold_lets_every_use_of_a_shared_weight_be_quantized(tmp_path):
    rng = np.random.default_rng(0)
    w = (rng.standard_normal((64, 64)) / 8).astype(np.float32)
    model = _shared_weight_model(w)
    assert fold_initializer_identities(model) == 1
    assert [n.op_type for n in model.graph.node] == ["MatMul", "MatMul"]
    assert fold_initializer_identities(model) == 0

    src = tmp_path / "shared.onnx"
    onnx.save(_shared_weight_model(w), str(src))
    out = tmp_path / "shared.int8.onnx"
    quantize_dynamic_int8(src, out)
    q = onnx.load(str(out))
    assert _float_matmuls(q) == []
    assert sum(n.op_type in ("MatMulInteger", "DynamicQuantizeMatMul") for n in q.graph.node) == 2
    x = rng.standard_normal((4, 64)).astype(np.float32)
    got = make_session(out).run(None, {"x": x})[0]
    want = (x @ w) @ w
    assert np.max(np.abs(got - want)) < 0.05 * np.max(np.abs(want))


def _int8_weights(model) -> list[np.ndarray]:
    return [numpy_helper.to_array(i) for i in model.graph.initializer if i.data_type == TensorProto.INT8
            and len(i.dims) >= 2]


def test_int8_weights_are_seven_bit_so_no_kernel_can_saturate(tmp_path):
    """AVX2 and AVX-512BW sum u8 x s8 pairs in int16: 2 x 255 x 127 overflows it, 2 x 255 x 64 does
    not. Full-range weights and activations are where 8-bit weights go wrong there (13.6 % of
    max|y| on one MatMul, measured on an AMD EPYC Zen 3)."""
    from ugotme.export.graphs.quantization import MAX_ABS_INT8_WEIGHT

    rng = np.random.default_rng(0)
    w = rng.uniform(-1, 1, (256, 256)).astype(np.float32)
    graph = helper.make_graph([helper.make_node("MatMul", ["x", "W"], ["y"])], "full_range",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["m", 256])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["m", 256])],
                              [numpy_helper.from_array(w, "W")])
    src, out = tmp_path / "full.onnx", tmp_path / "full.int8.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(src))
    quantize_dynamic_int8(src, out)
    weights = _int8_weights(onnx.load(str(out)))
    assert weights and max(int(np.abs(q.astype(np.int32)).max()) for q in weights) <= MAX_ABS_INT8_WEIGHT
    x = rng.uniform(0, 1, (16, 256)).astype(np.float32)
    got = make_session(out).run(None, {"x": x})[0]
    want = x @ w
    assert np.max(np.abs(got - want)) < 0.03 * np.max(np.abs(want))


def _conv_file(tmp_path, w: np.ndarray, size: int):
    """A one-Conv graph (3 x size x size in, ``w``'s output channels out, same padding) saved to disk."""
    graph = helper.make_graph([helper.make_node("Conv", ["x", "W"], ["y"], pads=[1, 1, 1, 1])], "conv",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, size, size])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, len(w), size, size])],
                              [numpy_helper.from_array(w, "W")])
    src = tmp_path / "conv.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(src))
    return src


def test_static_qdq_weights_are_seven_bit_too(tmp_path):
    from ugotme.export.graphs.quantization import MAX_ABS_INT8_WEIGHT, quantize_static_qdq

    rng = np.random.default_rng(1)
    src = _conv_file(tmp_path, rng.uniform(-1, 1, (8, 3, 3, 3)).astype(np.float32), 16)
    calib = [rng.uniform(-1, 1, (1, 3, 16, 16)).astype(np.float32) for _ in range(6)]
    out = quantize_static_qdq(src, tmp_path / "conv.int8.onnx", "x", calib)
    weights = _int8_weights(onnx.load(str(out)))
    assert weights and max(int(np.abs(q.astype(np.int32)).max()) for q in weights) <= MAX_ABS_INT8_WEIGHT


def test_static_calibration_reads_every_input(tmp_path):
    """The activation range comes from all calibration inputs, not only the last few (onnxruntime's
    CalibMaxIntermediateOutputs drops full groups of batches unread): one input far larger than
    the rest, placed first, must set the input's quantization scale."""
    from ugotme.export.graphs.quantization import quantize_static_qdq

    rng = np.random.default_rng(2)
    src = _conv_file(tmp_path, rng.uniform(-1, 1, (4, 3, 3, 3)).astype(np.float32), 8)
    calib = [np.full((1, 3, 8, 8), 100.0, np.float32)] + [rng.uniform(0, 1, (1, 3, 8, 8)).astype(np.float32)
                                                          for _ in range(8)]
    out = quantize_static_qdq(src, tmp_path / "conv.int8.onnx", "x", calib, preprocess=False)
    q = onnx.load(str(out))
    scales = [numpy_helper.to_array(i) for i in q.graph.initializer if i.name.startswith("x_scale")]
    assert scales and float(scales[0]) >= 100.0 / 255 * 0.99
