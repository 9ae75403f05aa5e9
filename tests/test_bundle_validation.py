"""A bundle whose files or graphs differ from its manifest is refused, and the error says what differs."""

from __future__ import annotations

import json
import shutil

import pytest

onnx = pytest.importorskip("onnx")

from stubs.make_stub_bundle import make_stub_bundle  # noqa: E402
from ugotme.runtime.bundle.loader import open_bundle  # noqa: E402
from ugotme.runtime.engine import Engine  # noqa: E402
from ugotme.runtime.errors import ManifestError  # noqa: E402
from ugotme.runtime.bundle.manifest import MANIFEST_NAME, sha256_file  # noqa: E402


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    return make_stub_bundle(tmp_path_factory.mktemp("pristine"))


@pytest.fixture
def bundle(pristine, tmp_path):
    out = tmp_path / "bundle"
    shutil.copytree(pristine, out)
    return out


def edit_manifest(bundle, fn) -> None:
    path = bundle / MANIFEST_NAME
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def test_pristine_bundle_opens(pristine):
    b = open_bundle(pristine)
    assert set(b.sessions) == set(b.manifest.graphs) and b.version == "stub@0.0.1-stub"


def test_hash_mismatch(bundle):
    with open(bundle / "fusion.onnx", "ab") as fh:
        fh.write(b"\0")
    with pytest.raises(ManifestError, match=r"fusion\.onnx: sha256 .* != manifest"):
        open_bundle(bundle)
    with pytest.raises(ManifestError, match=r"fusion\.onnx"):
        Engine.from_bundle(bundle)


def test_tokenizer_hash_mismatch(bundle):
    (bundle / "tokenizer.json").write_text((bundle / "tokenizer.json").read_text() + " ")
    with pytest.raises(ManifestError, match=r"tokenizer\.json: sha256"):
        open_bundle(bundle)


def test_missing_file(bundle):
    (bundle / "text_encoder.onnx").unlink()
    with pytest.raises(ManifestError, match=r"text_encoder\.onnx: missing"):
        open_bundle(bundle)


def test_missing_manifest(bundle):
    (bundle / MANIFEST_NAME).unlink()
    with pytest.raises(ManifestError, match="no manifest"):
        open_bundle(bundle)


def test_renamed_input(bundle):
    path = bundle / "face_encoder.onnx"
    model = onnx.load(str(path))
    model.graph.input[0].name = "images"
    for node in model.graph.node:
        node.input[:] = ["images" if n == "faces" else n for n in node.input]
    onnx.save(model, str(path))

    def rehash(d):
        d["graphs"]["face_encoder"]["files"]["fp32"]["sha256"] = sha256_file(path)
    edit_manifest(bundle, rehash)
    with pytest.raises(ManifestError, match=r"graph face_encoder .*input names \['images'\] != manifest \['faces'\]"):
        open_bundle(bundle)


def test_wrong_dtype(bundle):
    def declare_float(d):
        d["graphs"]["fusion"]["inputs"][3]["dtype"] = "float32"  # face_mask is int64 in the graph
    edit_manifest(bundle, declare_float)
    with pytest.raises(ManifestError, match="graph fusion .*input face_mask: dtype int64 != manifest float32"):
        open_bundle(bundle)


def test_wrong_fixed_axis(bundle):
    def declare_161(d):
        d["graphs"]["face_encoder"]["inputs"][0]["shape"][2] = 161
    edit_manifest(bundle, declare_161)
    with pytest.raises(ManifestError, match="input faces: axis 2 is 160, manifest says 161"):
        open_bundle(bundle)


def test_fixed_axis_where_manifest_says_dynamic(bundle):
    def declare_dynamic(d):
        d["graphs"]["mtcnn_rnet"]["inputs"][0]["shape"][2] = "side"
    edit_manifest(bundle, declare_dynamic)
    with pytest.raises(ManifestError, match="axis 2 is fixed 24, manifest says dynamic 'side'"):
        open_bundle(bundle)


def test_unknown_manifest_key(bundle):
    edit_manifest(bundle, lambda d: d["text"].update(surprise=1))
    with pytest.raises(ManifestError, match=r"manifest\.text: unknown keys \['surprise'\]"):
        open_bundle(bundle)


def test_tokenizer_not_matching_text_config(bundle):
    edit_manifest(bundle, lambda d: d["text"].update(mask_id=1))
    with pytest.raises(ManifestError, match="mask token"):
        Engine.from_bundle(bundle)
