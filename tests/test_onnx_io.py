"""externalize_weights: a graph's weights move into ``<file>.data`` beside it, whatever lies in the cwd."""

from __future__ import annotations

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
pytest.importorskip("torch")

from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from ugotme.export.graphs.onnx_io import ExportError, externalize_weights, graph_file  # noqa: E402
from ugotme.runtime.bundle.sessions import make_session  # noqa: E402


def _add_graph(path, weight: np.ndarray) -> None:
    graph = helper.make_graph([helper.make_node("Add", ["x", "w"], ["y"])], "g",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, list(weight.shape))],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, list(weight.shape))],
                              [numpy_helper.from_array(weight, "w")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 9
    onnx.save(model, str(path))


def test_weights_move_beside_the_graph_even_with_a_same_named_file_in_the_cwd(tmp_path, monkeypatch):
    bundle, cwd = tmp_path / "bundle", tmp_path / "cwd"
    bundle.mkdir()
    cwd.mkdir()
    (cwd / "g.onnx.data").write_bytes(b"not ours")  # onnx's own save refuses here (it checks the cwd)
    monkeypatch.chdir(cwd)
    weight = np.arange(4096, dtype=np.float32).reshape(64, 64)
    _add_graph(bundle / "g.onnx", weight)
    record = externalize_weights(bundle, graph_file(bundle, "g.onnx", "fp32"), min_bytes=0)
    assert record.data_file == "g.onnx.data" and (bundle / "g.onnx.data").stat().st_size >= weight.nbytes
    assert (bundle / "g.onnx").stat().st_size < 1024 and (cwd / "g.onnx.data").read_bytes() == b"not ours"
    x = np.ones_like(weight)
    assert np.array_equal(make_session(bundle / "g.onnx").run(None, {"x": x})[0], x + weight)


def test_a_data_file_already_beside_the_graph_is_an_error(tmp_path):
    _add_graph(tmp_path / "g.onnx", np.ones((64, 64), np.float32))
    (tmp_path / "g.onnx.data").write_bytes(b"old")
    with pytest.raises(ExportError):
        externalize_weights(tmp_path, graph_file(tmp_path, "g.onnx", "fp32"), min_bytes=0)
