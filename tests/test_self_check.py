"""The int8 self-check at load (torch-free, stub bundles): an int8 graph whose sample fails on this CPU
is replaced by its fp32 graph, and the engine, its stats, its replies and `ugotme check` say so."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")  # the stub bundle is written with onnx (not torch)

from onnx import numpy_helper  # noqa: E402

from stubs.make_stub_bundle import make_stub_bundle  # noqa: E402
from ugotme.runtime.bundle.loader import BundleOptions, LoadReason, open_bundle, open_graphs  # noqa: E402
from ugotme.runtime.cli.check import EXIT_FALLBACK, EXIT_OK, CheckOptions, run  # noqa: E402
from ugotme.runtime.bundle.cpu import Int8Kernel, int8_kernel, this_cpu  # noqa: E402
from ugotme.runtime.engine import Engine, EngineOptions  # noqa: E402
from ugotme.runtime.errors import ManifestError  # noqa: E402
from ugotme.runtime.bundle.manifest import ROLE_FUSION, GateRecord, GraphFile, Manifest, SelfCheck, sha256_file  # noqa: E402
from ugotme.runtime.notes import NoteCode  # noqa: E402
from ugotme.runtime.bundle.self_check import INPUT_PREFIX, REFERENCE_PREFIX, gate_value  # noqa: E402
from ugotme.runtime.bundle.sessions import make_session  # noqa: E402

TOLERANCE = 1e-4  # max |logit| deviation the stub's self-check allows


def _fusion_feeds(rng: np.random.Generator, manifest: Manifest) -> dict[str, np.ndarray]:
    tokens, frames, hidden = 12, 5, manifest.fusion.hidden_size
    return {"text_states": rng.standard_normal((2, tokens, hidden)).astype(np.float32),
            "text_mask": np.ones((2, tokens), np.int64),
            "face_embeddings": rng.standard_normal((2, frames, 512)).astype(np.float32),
            "face_mask": np.ones((2, frames), np.int64)}


def _with_int8_fusion(bundle: Path, *, scale: float, sample: bool = True) -> Path:
    """Give the stub's fusion an "int8" file: its fp32 graph with every weight times ``scale``
    (1.0: the same numbers; else off), with a self-check sample on the fp32 outputs."""
    manifest = Manifest.load(bundle)
    spec = manifest.graphs[ROLE_FUSION]
    model = onnx.load(str(bundle / spec.files["fp32"].file))
    for init in model.graph.initializer:
        arr = numpy_helper.to_array(init)
        if arr.dtype == np.float32:
            init.CopyFrom(numpy_helper.from_array(arr * np.float32(scale), init.name))
    rel = "fusion.int8.onnx"
    onnx.save(model, str(bundle / rel))
    check = None
    if sample:
        feeds = _fusion_feeds(np.random.default_rng(0), manifest)
        ref = make_session(bundle / spec.files["fp32"].file).run(["logits"], feeds)[0]
        np.savez(bundle / "fusion.int8.selfcheck.npz", **{INPUT_PREFIX + k: v for k, v in feeds.items()},
                 **{REFERENCE_PREFIX + "logits": ref})
        check = SelfCheck("fusion.int8.selfcheck.npz", sha256_file(bundle / "fusion.int8.selfcheck.npz"), "logits",
                          [GateRecord("logits int8 vs fp32", "max_abs_diff", 0.0, TOLERANCE)])
    spec.files["int8"] = GraphFile(rel, sha256_file(bundle / rel), (bundle / rel).stat().st_size, "int8",
                                   "dynamic-per-channel", self_check=check)
    spec.int8_status = "kept"
    manifest.export_cpu = this_cpu().record()
    manifest.write(bundle)
    return bundle


@pytest.fixture(scope="module")
def stub(tmp_path_factory) -> Path:
    return make_stub_bundle(tmp_path_factory.mktemp("stub") / "b")


def _copy(stub: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(stub, tmp_path / "b"))


def test_a_passing_int8_graph_is_used(stub, tmp_path):
    bundle = open_bundle(_with_int8_fusion(_copy(stub, tmp_path), scale=1.0))
    load = bundle.loads[ROLE_FUSION]
    assert (load.precision, load.reason) == ("int8", LoadReason.INT8_CHECKED)
    assert load.check is not None and load.check.passed and load.check.gates[0].value <= TOLERANCE
    assert bundle.chosen[ROLE_FUSION].file == "fusion.int8.onnx" and bundle.int8_fallbacks == []
    assert bundle.loads["text_encoder"].reason is LoadReason.FP32_ONLY


def test_a_failing_int8_graph_falls_back_to_fp32_everywhere_it_shows(stub, tmp_path, capsys):
    path = _with_int8_fusion(_copy(stub, tmp_path), scale=1.5)
    bundle = open_bundle(path)
    load = bundle.loads[ROLE_FUSION]
    assert (load.precision, load.reason) == ("fp32", LoadReason.INT8_FELL_BACK)
    assert load.check is not None and not load.check.passed and load.check.gates[0].value > TOLERANCE
    assert bundle.chosen[ROLE_FUSION].file == "fusion.onnx" and bundle.int8_fallbacks == [ROLE_FUSION]
    # the fp32 session really is the one loaded: its outputs equal the sample's reference
    feeds = _fusion_feeds(np.random.default_rng(0), bundle.manifest)
    ref = make_session(path / "fusion.onnx").run(["logits"], feeds)[0]
    assert np.array_equal(bundle.sessions[ROLE_FUSION].run(["logits"], feeds)[0], ref)

    with Engine(bundle, EngineOptions.of(seed=0, worker=False)) as eng:
        reply = eng.on_turn("I got the job!", 0.0, 1.5)
        assert NoteCode.INT8_FALLBACK in [n.code for n in reply.notes]
        stats = eng.stats()
        assert stats.int8_fallbacks == [ROLE_FUSION] and stats.graph_precision[ROLE_FUSION] == "fp32"
        assert eng.int8_fallbacks == [ROLE_FUSION]

    assert run(CheckOptions(path, json=True)) == EXIT_FALLBACK
    report = json.loads(capsys.readouterr().out)
    assert report["int8_fallbacks"] == [ROLE_FUSION]
    assert report["graphs"][ROLE_FUSION]["reason"] == LoadReason.INT8_FELL_BACK.value
    assert report["export_cpu"]["int8_kernel"] == this_cpu().kernel.value
    assert run(CheckOptions(path, precision="fp32")) == EXIT_OK
    assert "FALLBACK" not in capsys.readouterr().out

    with pytest.raises(ManifestError, match="self-check"):  # int8 demanded: refused, not swapped
        open_graphs(path, [ROLE_FUSION], BundleOptions(precision="int8"))
    off = open_bundle(path, BundleOptions(self_check=False))
    assert off.loads[ROLE_FUSION].reason is LoadReason.INT8_CHECK_OFF and off.int8_fallbacks == []


def test_an_int8_graph_without_a_sample_is_used_and_called_unmeasured(stub, tmp_path, capsys):
    path = _with_int8_fusion(_copy(stub, tmp_path), scale=1.5, sample=False)
    bundle = open_bundle(path)
    assert bundle.loads[ROLE_FUSION].reason is LoadReason.INT8_UNCHECKED
    assert run(CheckOptions(path)) == EXIT_OK
    assert "unmeasured on this CPU" in capsys.readouterr().out


def test_the_sample_is_hashed_like_every_bundle_file(stub, tmp_path):
    path = _with_int8_fusion(_copy(stub, tmp_path), scale=1.0)
    with np.load(path / "fusion.int8.selfcheck.npz") as data:
        arrays = {k: data[k] for k in data.files}
    arrays[REFERENCE_PREFIX + "logits"] = arrays[REFERENCE_PREFIX + "logits"] + 1.0  # a forged reference
    np.savez(path / "fusion.int8.selfcheck.npz", **arrays)
    with pytest.raises(ManifestError, match="selfcheck"):
        open_bundle(path)


def test_metrics_match_their_definitions():
    ref = np.array([[1.0, 0.0], [0.0, 2.0]])
    got = np.array([[1.0, 0.1], [0.0, 1.5]])
    assert gate_value("max_abs_diff", got, ref) == pytest.approx(0.5)
    assert gate_value("max_abs_diff_relative", got, ref) == pytest.approx(0.25)
    assert gate_value("cosine_min", got, ref) == pytest.approx(1 / np.sqrt(1.01))
    assert gate_value("argmax_agreement", got, ref) == 1.0
    with pytest.raises(ManifestError):
        gate_value("no_such_metric", got, ref)


@pytest.mark.parametrize("flags, kernel", [
    ({"avx2", "fma"}, Int8Kernel.AVX2),
    ({"avx2", "avx512f", "avx512bw"}, Int8Kernel.AVX512),
    ({"avx2", "avx_vnni"}, Int8Kernel.AVX_VNNI),
    ({"avx2", "avx512bw", "avx512_vnni"}, Int8Kernel.AVX512_VNNI),
    ({"avx2", "avx512bw", "avx512_vnni", "amx_tile", "amx_int8"}, Int8Kernel.AMX),
    (set(), Int8Kernel.OTHER),
])
def test_int8_kernel_follows_the_isa(flags, kernel):
    assert int8_kernel(frozenset(flags)) is kernel
    assert kernel.saturates == (kernel in (Int8Kernel.AVX2, Int8Kernel.AVX512))


def test_this_cpu_is_recorded_in_manifest_form():
    cpu = this_cpu()
    record = cpu.record()
    assert record.int8_kernel == cpu.kernel.value and record.cores >= 1 and record.model
    assert dataclasses.asdict(record)["flags"] == sorted(cpu.flags)


def test_the_server_says_so_in_describe_stats_and_every_reply(stub, tmp_path):
    from ugotme.robot_client.link import LinkOptions, NativeLink
    from ugotme.server.server import Server, ServerOptions

    engine = Engine.from_bundle(_with_int8_fusion(_copy(stub, tmp_path), scale=1.5), EngineOptions.of(seed=0))
    server = Server(engine, ServerOptions(frame_port=0, turn_port=0, poll_ms=20)).start()
    link = NativeLink(LinkOptions(frame_port=server.frame_port, turn_port=server.turn_port, timeout_s=10.0))
    try:
        assert link.describe().int8_fallbacks == [ROLE_FUSION]
        reply = link.turn("I got the job!", end=1.0, duration=1.0)
        assert NoteCode.INT8_FALLBACK.value in (reply.note_codes or [])
        assert link.stats().engine["int8_fallbacks"] == [ROLE_FUSION]
    finally:
        link.close()
        server.stop()
        engine.close()
