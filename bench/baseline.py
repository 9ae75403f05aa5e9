"""The PyTorch baseline: the bundle's own weights in PyTorch eager mode, run the way the paper's
reference server runs them -- everything at the end of the turn.

Per turn (``TorchBaseline.end_of_turn``): decode every buffered JPEG frame of the utterance (up to
``max_frames``), detect faces with the facenet-style eager MTCNN (``export.models.mtcnn_torch.TorchMTCNN``),
keep the most confident face (the reference's choice), crop it and area-resize to 160x160, scale
to [-1, 1), subtract the first face (neutral normalisation), then the torch VL2E forward on the
text padded to ``text_max_tokens`` (256) and the faces padded to ``max_frames`` (100) slots:
InceptionResnetV1 on the real frames, the RoBERTa/MiniLM text encoder, the fusion head.

The torch model is rebuilt as the exporter built the bundle (``export.graphs.bundle_writer``'s default
and paper-size sources: real MiniLM / seeded RoBERTa-large-shaped text encoder, seeded fusion),
and the face encoder's weights are copied from the bundle's own fp32 graph (the exporter
re-estimates a random InceptionResnetV1's BatchNorm statistics on real faces, which rebuilding the
source does not repeat); :meth:`TorchBaseline.parity`
then checks text states, face embeddings and fusion logits against the bundle's fp32 ONNX graphs,
so the report shows that both sides run the same weights. Bundles from a user checkpoint are not
rebuilt here (``BaselineUnavailable``).

Needs the export extra (torch, transformers); torch threads are pinned with
``torch.set_num_threads``.
"""

from __future__ import annotations

import logging
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Optional, Sequence

import cv2
import numpy as np

from ugotme.runtime.errors import UGotMeError
from ugotme.runtime.bundle.manifest import Manifest
from ugotme.runtime.text.prompt import pad_batch

from .dialogue import DialogueText, tokens_of_length
from .report import Row, latency_row
from .stages import OrtStages, StageInputs
from .stats import TimingPlan, time_calls

log = logging.getLogger(__name__)

__all__ = ["TorchBaseline", "BaselineUnavailable", "pin_torch_threads"]

_SOURCES = {"ugotme-default": "default", "ugotme-paper-size": "paper_size"}


class BaselineUnavailable(UGotMeError, RuntimeError):
    """The torch model of this bundle cannot be rebuilt here (no torch, or a user checkpoint)."""


def pin_torch_threads(threads: int) -> dict[str, int]:
    """torch.set_num_threads(threads) and one inter-op thread (where still allowed)."""
    import torch

    torch.set_num_threads(int(threads))
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # only allowed before the first parallel work; keep what is set
        pass
    return {"torch_intra_op_threads": torch.get_num_threads(),
            "torch_inter_op_threads": torch.get_num_interop_threads()}


@dataclass
class TurnSplit:
    """Milliseconds of one baseline turn by part."""

    decode_detect_crop_ms: float
    model_ms: float  # VL2E forward: face encoder + text encoder + fusion
    faces: int


def _onnx_tensors(path: Path) -> tuple[Any, dict[str, np.ndarray]]:
    """The graph of an ONNX file and its constant tensors (initializers and Constant nodes) by name."""
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(path))
    tensors = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    for node in model.graph.node:
        if node.op_type == "Constant":
            for attr in node.attribute:
                if attr.name == "value":
                    tensors[node.output[0]] = numpy_helper.to_array(attr.t)
    aliases = [n for n in model.graph.node if n.op_type == "Identity"]  # deduplicated constants
    changed = True
    while changed:
        changed = False
        for node in aliases:
            if node.input[0] in tensors and node.output[0] not in tensors:
                tensors[node.output[0]] = tensors[node.input[0]]
                changed = True
    return model.graph, {k: np.array(v) for k, v in tensors.items()}


def load_face_encoder_from_onnx(encoder: Any, path: Path) -> None:
    """Copy the weights of a bundle's fp32 ``face_encoder.onnx`` into a torch InceptionResnetV1.

    The exporter folds each BatchNorm into the conv before it; the graph's Conv nodes come in the
    order of the module's Conv2d layers. Each folded conv goes back into its ``BasicConv2d`` with
    the BatchNorm made an exact identity plus the folded bias (weight 1, mean 0, variance
    1 - eps, so the scale is exactly 1); ``last_linear`` and ``last_bn`` are copied as they are.
    Raises BaselineUnavailable when the graph does not line up with the module.
    """
    import torch
    from torch import nn

    graph, tensors = _onnx_tensors(path)
    convs = [n for n in graph.node if n.op_type == "Conv"]
    bn_of = {id(m.conv): m.bn for m in encoder.modules() if hasattr(m, "conv") and hasattr(m, "bn")}
    layers = [m for m in encoder.modules() if isinstance(m, nn.Conv2d)]
    if len(convs) != len(layers):
        raise BaselineUnavailable(f"{path.name}: {len(convs)} Conv nodes for {len(layers)} Conv2d layers")
    with torch.no_grad():
        for node, conv in zip(convs, layers):
            w = tensors.get(node.input[1])
            b = tensors.get(node.input[2]) if len(node.input) > 2 else None
            if w is None or tuple(w.shape) != tuple(conv.weight.shape):
                raise BaselineUnavailable(f"{path.name}: conv {node.name} does not match {tuple(conv.weight.shape)}")
            conv.weight.copy_(torch.from_numpy(w))
            bias = torch.from_numpy(b) if b is not None else torch.zeros(w.shape[0])
            bn = bn_of.get(id(conv))
            if bn is not None:
                bn.weight.fill_(1.0)
                bn.bias.copy_(bias)
                bn.running_mean.zero_()
                bn.running_var.fill_(1.0 - bn.eps)
            elif conv.bias is not None:
                conv.bias.copy_(bias)
        matmul = next((n for n in graph.node if n.op_type in ("MatMul", "Gemm")), None)
        lw = tensors.get(matmul.input[1]) if matmul is not None else None
        if lw is None or tuple(lw.shape[::-1]) != tuple(encoder.last_linear.weight.shape):
            raise BaselineUnavailable(f"{path.name}: no last_linear weight of the expected shape")
        encoder.last_linear.weight.copy_(torch.from_numpy(np.ascontiguousarray(lw.T)))
        for name in ("weight", "bias", "running_mean", "running_var"):
            value = tensors.get(f"last_bn.{name}")
            if value is None:
                raise BaselineUnavailable(f"{path.name}: last_bn.{name} missing")
            getattr(encoder.last_bn, name).copy_(torch.from_numpy(value))


class TorchBaseline:
    """The torch VL2E of a bundle plus TorchMTCNN (see the module docstring)."""

    def __init__(self, model: Any, manifest: Manifest, label: str) -> None:
        from ugotme.export.models.mtcnn_torch import TorchMTCNN

        self.model = model.eval()
        self.manifest = manifest
        self.label = label
        self.mtcnn = TorchMTCNN(config=manifest.detector)
        self.config = model.config

    @classmethod
    def from_bundle(cls, bundle_dir: Path, label: str, meld_dir: Optional[Path]) -> "TorchBaseline":
        """Rebuild the exporter's torch model for a default or paper-size bundle."""
        try:
            import torch  # noqa: F401

            from ugotme.export.graphs.bundle_writer import ExportOptions, _load_source
        except ImportError as exc:
            raise BaselineUnavailable(f"the PyTorch baseline needs the export extra: {exc}") from exc
        manifest = Manifest.load(Path(bundle_dir))
        source = _SOURCES.get(manifest.bundle_name)
        if source is None:
            raise BaselineUnavailable(
                f"bundle {manifest.bundle_name!r}: only the default and paper-size bundles can be rebuilt in "
                "torch here (a checkpoint bundle's weights live in the user's checkpoint)")
        from .dialogue import resolve_meld_dir

        meld_dir = resolve_meld_dir(meld_dir)  # the paper-size BPE is retrained from MELD train
        with tempfile.TemporaryDirectory(prefix="ugotme-baseline-") as tmp:
            opts = ExportOptions(out=Path(tmp) / "unused", variant=manifest.fusion.variant,
                                 padding=manifest.fusion.padding, meld_dir=meld_dir, **{source: True})
            t0 = time.perf_counter()
            try:
                src = _load_source(opts, meld_dir, Path(tmp))
            except UGotMeError as exc:
                raise BaselineUnavailable(f"the {source} torch model could not be rebuilt: {exc}") from exc
            log.info("baseline: rebuilt the %s torch model in %.1f s", source, time.perf_counter() - t0)
        # A random face encoder's BatchNorm statistics are re-estimated on real faces at export, which
        # rebuilding the source does not repeat, so take the bundle's own weights from its fp32 graph.
        face_file = Path(bundle_dir) / manifest.graphs["face_encoder"].files["fp32"].file
        load_face_encoder_from_onnx(src.model.vision_encoder, face_file)
        return cls(src.model, manifest, label)

    # --- same weights? ----------------------------------------------------------------------
    def parity(self, ours: OrtStages, inputs: StageInputs) -> dict[str, float]:
        """Max |torch - onnx fp32| of text states, face embeddings and fusion logits on real inputs."""
        import torch

        from ugotme.runtime.vision.face_encoder import FaceEncoder
        from ugotme.runtime.turn.fusion import Fusion, pad_faces
        from ugotme.runtime.bundle.manifest import ROLE_FACE, ROLE_FUSION, ROLE_TEXT
        from ugotme.runtime.text.encoder import TextEncoder

        m = self.manifest
        ids = tokens_of_length(ours.tokenizer, inputs.text, 32)
        mask = np.ones_like(ids)
        faces = inputs.faces[:4]
        with torch.no_grad():
            t_states = self.model.text_states(torch.from_numpy(ids), torch.from_numpy(mask)).numpy()
            t_emb = self.model.face_embeddings(torch.from_numpy(faces)).numpy()
        o_states = TextEncoder(ours.session(ROLE_TEXT, "fp32"), m.graphs[ROLE_TEXT], m.text).encode(ids, mask)
        o_emb = FaceEncoder(ours.session(ROLE_FACE, "fp32"), m.graphs[ROLE_FACE]).encode(faces)
        face_emb, face_mask = pad_faces(o_emb, m.fusion)
        o_logits = Fusion(ours.session(ROLE_FUSION, "fp32"), m.graphs[ROLE_FUSION], m.fusion).logits(
            o_states, mask, face_emb, face_mask)
        with torch.no_grad():
            t_logits = self.model.fusion()(torch.from_numpy(o_states), torch.from_numpy(mask),
                                           torch.from_numpy(face_emb), torch.from_numpy(face_mask)).numpy()
        for role in (ROLE_TEXT, ROLE_FACE, ROLE_FUSION):
            ours.release(role)
        return {"text_states_max_abs_diff": float(np.abs(t_states - o_states).max()),
                "face_embeddings_max_abs_diff": float(np.abs(t_emb - o_emb).max()),
                "fusion_logits_max_abs_diff": float(np.abs(t_logits - o_logits).max())}

    # --- stage rows (torch side of each ours/torch pair) ---------------------------------------
    def stage_rows(self, inputs: StageInputs, plan: TimingPlan, text_lengths: Sequence[int],
                   face_batches: Sequence[int], tokenizer: Any) -> Iterator[Row]:
        import torch

        for name, images in inputs.images_bgr.items():
            rgbs = [np.ascontiguousarray(im[:, :, ::-1]) for im in images]
            state = {"i": 0}

            def detect() -> object:
                state["i"] += 1
                return self.mtcnn.detect(rgbs[state["i"] % len(rgbs)])
            yield latency_row(f"mtcnn {name} torch-eager", "stage", time_calls(detect, plan), self.label,
                              "TorchMTCNN (facenet-style eager), RGB input prepared beforehand")
        with torch.no_grad():
            for b in face_batches:
                batch = torch.from_numpy(np.ascontiguousarray(inputs.faces[:b]))
                samples = time_calls(lambda: self.model.face_embeddings(batch), plan)
                yield latency_row(f"face_encoder b{b} torch per face", "stage", [s / b for s in samples],
                                  self.label, f"InceptionResnetV1 eager, batch of {b}; ms per face", batch=b)
            for t in text_lengths:
                if t > self.manifest.text.max_tokens:
                    continue
                ids = torch.from_numpy(tokens_of_length(tokenizer, inputs.text, t))
                mask = torch.ones_like(ids)
                yield latency_row(f"text_encoder {t} tok torch", "stage",
                                  time_calls(lambda: self.model.text_states(ids, mask), plan), self.label,
                                  "eager, batch 1, real text", tokens=t)

    # --- the reference-style turn --------------------------------------------------------------
    def end_of_turn(self, jpegs: Sequence[bytes], ids: np.ndarray) -> tuple[np.ndarray, TurnSplit]:
        """One turn computed at its end. jpegs: the utterance's frames (JPEG bytes, first
        ``max_frames`` used); ids: (T,) int64 unpadded prompt. Returns (7,) logits and the split."""
        import torch
        import torch.nn.functional as F

        cfg = self.config
        face_cfg = self.manifest.face
        size = int(face_cfg.crop_size)
        t0 = time.perf_counter()
        crops = []
        with torch.no_grad():
            for data in jpegs[:cfg.max_frames]:
                bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
                rgb = np.ascontiguousarray(bgr[:, :, ::-1])
                boxes, probs, _ = self.mtcnn.detect(rgb)
                if len(boxes) == 0:
                    continue
                x1, y1, x2, y2 = boxes[int(np.argmax(probs))]  # the reference keeps the most confident
                h, w = rgb.shape[:2]
                x0, y0 = int(max(x1, 0)), int(max(y1, 0))
                x3, y3 = int(min(x2, w)), int(min(y2, h))
                if x3 <= x0 or y3 <= y0:
                    continue
                img = torch.from_numpy(rgb[y0:y3, x0:x3]).permute(2, 0, 1)[None].float()
                face = F.interpolate(img, size=(size, size), mode="area")[0]
                crops.append((face - face_cfg.pixel_offset) * face_cfg.pixel_scale)
            t1 = time.perf_counter()
            slots = cfg.max_frames
            vision = torch.zeros(1, slots, 3, size, size)
            vmask = torch.zeros(1, slots, dtype=torch.long)
            if crops:
                stacked = torch.stack(crops)
                if face_cfg.neutral_normalisation == "delta_first_face":
                    stacked = stacked - stacked[0:1]
                vision[0, :len(crops)] = stacked
                vmask[0, :len(crops)] = 1
            padded, _ = pad_batch([ids[-cfg.text_max_tokens:]], cfg.text_max_tokens, cfg.pad_id)
            logits = self.model(torch.from_numpy(padded), vision, vmask)[0].numpy()
        t2 = time.perf_counter()
        return logits, TurnSplit((t1 - t0) * 1e3, (t2 - t1) * 1e3, len(crops))

    def turn_rows(self, jpegs: Sequence[bytes], size_name: str, text: DialogueText, ours: OrtStages,
                  plan: TimingPlan) -> list[Row]:
        """Rows of the end-of-turn baseline (whole turn, and its two parts)."""
        ids = ours.prompt_ids(text)
        splits: list[TurnSplit] = []
        samples = time_calls(lambda: splits.append(self.end_of_turn(jpegs, ids)[1]), plan)
        splits = splits[-len(samples):]
        n = min(len(jpegs), self.config.max_frames)
        note = (f"{n} JPEG frames {size_name} decoded+detected+encoded at turn end, "
                f"text padded to {self.config.text_max_tokens} (real {len(ids)}), {self.config.max_frames} "
                f"face slots; torch eager")
        whole = latency_row("turn baseline (end of turn, torch eager)", "baseline", samples, self.label, note,
                            faces=splits[-1].faces if splits else 0)
        return [whole,
                latency_row("  baseline part: decode+MTCNN+crop", "baseline",
                            [s.decode_detect_crop_ms for s in splits], self.label, f"{n} frames"),
                latency_row("  baseline part: VL2E forward", "baseline", [s.model_ms for s in splits],
                            self.label, "face encoder on the real frames + text encoder + fusion")]

