"""Write a tiny but complete bundle for runtime tests (needs the ``onnx`` package, not torch).

All six graphs have exactly the manifest's signatures (``graph_signature``) with small hidden
sizes and deterministic weights, so outputs depend on the inputs:

* mtcnn_pnet / rnet / onet: a conv / dense layer whose face probability stays ~1e-4, so the stub
  detector never finds a face; with ``bright_faces=True`` the probability is a steep function of
  the window's mean brightness instead, so bright patches on a dark frame are "faces" (torch-free
  tests of the face path: ``bright_face_frame``). Real MTCNN graphs can be passed in
  (``mtcnn_files``) for tests that need real faces.
* face_encoder: 20x20 average pooling -> dense -> L2 normalisation (N, 512).
* text_encoder: embedding lookup * attention mask -> tanh (B, T, text_hidden).
* fusion ("masked" variant, so it does not depend on padding): masked means of the text states
  and of the face embeddings -> concat -> dense -> logits (B, 7).
* tokenizer.json: a WordPiece tokenizer (lower-cased; common words, single characters and
  ``##`` continuations) with BERT-style [CLS]/[SEP]/[PAD]/[MASK], built with ``tokenizers``.

Usage: ``python tests/stubs/make_stub_bundle.py OUT_DIR`` or ``make_stub_bundle(out_dir)``.
"""

from __future__ import annotations

import argparse
import shutil
import string
import sys
from pathlib import Path
from typing import Optional

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper
from tokenizers import Tokenizer, decoders, models, normalizers, pre_tokenizers, processors

from ugotme.runtime.bundle.manifest import (GRAPH_ROLES, LABELS, ROLE_FACE, ROLE_FUSION, ROLE_ONET, ROLE_PNET,
                                            ROLE_RNET, ROLE_TEXT, DetectorConfig, FacePreprocess, FusionConfig,
                                            GraphFile, GraphSpec, Manifest, TensorSpec, graph_signature, sha256_file)
from ugotme.runtime.text.prompt import infer_text_config

OPSET = 17
TEXT_HIDDEN = 16
FACE_DIM = 512
_ONNX_TYPES = {"float32": TensorProto.FLOAT, "int64": TensorProto.INT64}
_WORDS = ("the a an i you he she it we they me my your is are was were be been do did not no yes "
          "oh what why how who where when this that there here and or but so to of in on for with at "
          "from up down out about just like know think feel feels love hate happy sad angry scared "
          "great good bad okay ok god really right well hey hi hello sorry thanks please can could "
          "would will go going get got see look come want need tell said say speaker utterance").split()


def _vi(spec: TensorSpec):
    return helper.make_tensor_value_info(spec.name, _ONNX_TYPES[spec.dtype], list(spec.shape))


def _init(name: str, arr: np.ndarray):
    return numpy_helper.from_array(np.ascontiguousarray(arr), name)


def _model(sig, nodes, inits, name: str) -> onnx.ModelProto:
    graph = helper.make_graph(nodes, name, [_vi(t) for t in sig.inputs], [_vi(t) for t in sig.outputs],
                              initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                              producer_name="ugotme-stub")
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def _w(rng: np.random.Generator, *shape: int, scale: float = 0.05) -> np.ndarray:
    return (rng.standard_normal(shape) * scale).astype(np.float32)


def _no_face_bias(n: int) -> np.ndarray:
    b = np.zeros(n, np.float32)
    b[0], b[1] = 5.0, -5.0  # softmax -> face probability ~ 5e-5
    return b


BRIGHT_GAIN = 40.0  # face logit = gain * (mean of the window in [-1, 1] - BRIGHT_LEVEL)
BRIGHT_LEVEL = 0.5


def _bright_weights(n_in: int, spatial: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Face-probability weights (2, n_in) and bias (2,): class 1's logit rises with the mean input."""
    w = np.zeros((2, n_in), np.float32)
    w[1] = BRIGHT_GAIN / n_in
    return w.reshape(2, *spatial), np.array([0.0, -BRIGHT_GAIN * BRIGHT_LEVEL], np.float32)


def bright_face_frame(width: int, height: int, box: tuple[int, int, int, int], seed: int = 0) -> np.ndarray:
    """A dark BGR frame with one bright textured square (x1, y1, x2, y2): the bright-faces stub
    detector's face. The texture (seeded) makes each frame's crop, and embedding, its own."""
    img = np.full((height, width, 3), 10, np.uint8)
    x1, y1, x2, y2 = box
    tex = np.random.default_rng(seed).integers(225, 256, (y2 - y1, x2 - x1, 3))
    img[y1:y2, x1:x2] = tex.astype(np.uint8)
    return img


def pnet(rng, bright: bool = False):
    sig = graph_signature(ROLE_PNET)
    wp, bp = (_bright_weights(3 * 12 * 12, (3, 12, 12)) if bright
              else (_w(rng, 2, 3, 12, 12, scale=0.001), _no_face_bias(2)))
    inits = [_init("wr", _w(rng, 4, 3, 12, 12, scale=0.001) * (0 if bright else 1)),
             _init("br", np.zeros(4, np.float32)), _init("wp", wp), _init("bp", bp)]
    nodes = [helper.make_node("Conv", ["image", "wr", "br"], ["reg"], strides=[2, 2]),
             helper.make_node("Conv", ["image", "wp", "bp"], ["logit"], strides=[2, 2]),
             helper.make_node("Softmax", ["logit"], ["prob"], axis=1)]
    return _model(sig, nodes, inits, "stub_pnet")


def dense_net(rng, role: str, size: int, bright: bool = False):
    sig = graph_signature(role)
    n_in = 3 * size * size
    inits = [_init("shape", np.array([0, -1], np.int64))]
    nodes = [helper.make_node("Reshape", ["crops", "shape"], ["flat"])]
    for out in sig.outputs:
        k = out.shape[1]
        bias = _no_face_bias(k) if out.name == "prob" else np.zeros(k, np.float32)
        w = _w(rng, n_in, k, scale=0.0005)
        if bright:  # no box regression or landmarks; the probability from the crop's brightness
            w = np.zeros_like(w)
            if out.name == "prob":
                wb, bias = _bright_weights(n_in, (n_in,))
                w = np.ascontiguousarray(wb.T)
        inits += [_init(f"w_{out.name}", w), _init(f"b_{out.name}", bias)]
        target = "logit" if out.name == "prob" else out.name
        nodes.append(helper.make_node("Gemm", ["flat", f"w_{out.name}", f"b_{out.name}"], [target]))
    nodes.append(helper.make_node("Softmax", ["logit"], ["prob"], axis=1))
    return _model(sig, nodes, inits, f"stub_{role}")


def face_encoder(rng):
    sig = graph_signature(ROLE_FACE, face_dim=FACE_DIM)
    inits = [_init("w", _w(rng, 3 * 8 * 8, FACE_DIM, scale=0.5)), _init("b", _w(rng, FACE_DIM, scale=0.1)),
             _init("shape", np.array([0, -1], np.int64))]
    nodes = [helper.make_node("AveragePool", ["faces"], ["pooled"], kernel_shape=[20, 20], strides=[20, 20]),
             helper.make_node("Reshape", ["pooled", "shape"], ["flat"]),
             helper.make_node("Gemm", ["flat", "w", "b"], ["raw"]),
             helper.make_node("LpNormalization", ["raw"], ["embeddings"], axis=1, p=2)]
    return _model(sig, nodes, inits, "stub_face_encoder")


def text_encoder(rng, vocab_size: int):
    sig = graph_signature(ROLE_TEXT, text_hidden=TEXT_HIDDEN)
    inits = [_init("emb", _w(rng, vocab_size, TEXT_HIDDEN, scale=1.0)), _init("axis", np.array([-1], np.int64))]
    nodes = [helper.make_node("Gather", ["emb", "input_ids"], ["e"]),
             helper.make_node("Cast", ["attention_mask"], ["m"], to=TensorProto.FLOAT),
             helper.make_node("Unsqueeze", ["m", "axis"], ["m3"]),
             helper.make_node("Mul", ["e", "m3"], ["em"]),
             helper.make_node("Tanh", ["em"], ["hidden_states"])]
    return _model(sig, nodes, inits, "stub_text_encoder")


def fusion(rng):
    sig = graph_signature(ROLE_FUSION, text_hidden=TEXT_HIDDEN, face_dim=FACE_DIM)
    one = np.array([1.0], np.float32)
    inits = [_init("axis", np.array([-1], np.int64)), _init("one", one),
             _init("w", _w(rng, TEXT_HIDDEN + FACE_DIM, len(LABELS), scale=1.0)),
             _init("b", _w(rng, len(LABELS), scale=0.1))]
    nodes = []
    for states, mask, tag in (("text_states", "text_mask", "t"), ("face_embeddings", "face_mask", "f")):
        nodes += [helper.make_node("Cast", [mask], [f"{tag}m"], to=TensorProto.FLOAT),
                  helper.make_node("Unsqueeze", [f"{tag}m", "axis"], [f"{tag}m3"]),
                  helper.make_node("Mul", [states, f"{tag}m3"], [f"{tag}x"]),
                  helper.make_node("ReduceSum", [f"{tag}x", "one_axis"], [f"{tag}s"], keepdims=0),
                  helper.make_node("ReduceSum", [f"{tag}m", "axis"], [f"{tag}n"], keepdims=1),
                  helper.make_node("Max", [f"{tag}n", "one"], [f"{tag}d"]),
                  helper.make_node("Div", [f"{tag}s", f"{tag}d"], [f"{tag}mean"])]
    inits.append(_init("one_axis", np.array([1], np.int64)))
    nodes += [helper.make_node("Concat", ["tmean", "fmean"], ["cat"], axis=1),
              helper.make_node("Gemm", ["cat", "w", "b"], ["logits"])]
    return _model(sig, nodes, inits, "stub_fusion")


def tokenizer(path: Path) -> int:
    """Write the stub tokenizer.json; returns its vocabulary size."""
    specials = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]"]
    chars = list(string.ascii_lowercase + string.digits + string.punctuation)
    vocab_list = specials + list(dict.fromkeys(_WORDS)) + chars + [f"##{c}" for c in chars]
    vocab = {tok: i for i, tok in enumerate(vocab_list)}
    tk = Tokenizer(models.WordPiece(vocab, unk_token="[UNK]", max_input_chars_per_word=100))
    tk.normalizer = normalizers.BertNormalizer(lowercase=True)
    tk.pre_tokenizer = pre_tokenizers.BertPreTokenizer()
    tk.post_processor = processors.TemplateProcessing(
        single="[CLS] $A [SEP]", pair="[CLS] $A [SEP] $B [SEP]",
        special_tokens=[("[CLS]", vocab["[CLS]"]), ("[SEP]", vocab["[SEP]"])])
    tk.decoder = decoders.WordPiece()
    tk.add_special_tokens(specials)
    tk.save(str(path))
    return len(vocab)


def make_stub_bundle(out_dir: Path, *, padding: str = "exact", max_tokens: int = 64, max_frames: int = 100,
                     mtcnn_files: Optional[dict[str, Path]] = None, seed: int = 0,
                     bundle_version: str = "0.0.1-stub", bright_faces: bool = False) -> Path:
    """Write the stub bundle into ``out_dir`` (created). ``mtcnn_files``: role -> an ONNX file to
    copy instead of the stub (real MTCNN graphs); ``bright_faces``: the stub detector finds bright
    squares (see the module docstring). Returns ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    vocab_size = tokenizer(out / "tokenizer.json")
    models_by_role = {ROLE_PNET: pnet(rng, bright_faces), ROLE_RNET: dense_net(rng, ROLE_RNET, 24, bright_faces),
                      ROLE_ONET: dense_net(rng, ROLE_ONET, 48, bright_faces), ROLE_FACE: face_encoder(rng),
                      ROLE_TEXT: text_encoder(rng, vocab_size), ROLE_FUSION: fusion(rng)}
    graphs: dict[str, GraphSpec] = {}
    for role in GRAPH_ROLES:
        rel = f"{role}.onnx"
        real = (mtcnn_files or {}).get(role)
        if real is not None:
            shutil.copyfile(real, out / rel)
        else:
            onnx.save(models_by_role[role], str(out / rel))
        sig = graph_signature(role, text_hidden=TEXT_HIDDEN, face_dim=FACE_DIM)
        path = out / rel
        graphs[role] = GraphSpec(
            inputs=list(sig.inputs), outputs=list(sig.outputs),
            files={"fp32": GraphFile(rel, sha256_file(path), path.stat().st_size, "fp32")},
            trained=real is not None, weights_source="real MTCNN" if real is not None else "stub (random)")
    text = infer_text_config(out / "tokenizer.json", max_tokens=max_tokens, hidden_size=TEXT_HIDDEN,
                             source="stub WordPiece")
    manifest = Manifest(
        bundle_name="stub", bundle_version=bundle_version, created_utc="1970-01-01T00:00:00Z",
        exporter_versions={"onnx": onnx.__version__}, labels=list(LABELS), graphs=graphs,
        detector=DetectorConfig(),
        face=FacePreprocess(max_frames=max_frames, min_size=16 if bright_faces else FacePreprocess.min_size), text=text,
        fusion=FusionConfig(variant="masked", padding=padding, text_tokens=max_tokens,
                            max_frames=max_frames, hidden_size=TEXT_HIDDEN),
        extra_files={"tokenizer.json": sha256_file(out / "tokenizer.json")},
        description="stub bundle for runtime tests: random weights, not a model")
    manifest.validate()
    manifest.write(out)
    return out


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--padding", choices=["exact", "dynamic"], default="exact")
    args = parser.parse_args(argv)
    make_stub_bundle(args.out, padding=args.padding)
    return 0


if __name__ == "__main__":
    sys.exit(main())
