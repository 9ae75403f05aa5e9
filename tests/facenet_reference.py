"""Test helper: run facenet-pytorch's REAL ``detect_face`` with our loaded P/R/O nets.

facenet-pytorch cannot be imported here (its ``__init__`` needs torchvision, which cannot be
installed beside our torch). ``detect_face.py`` itself only needs ``torchvision.ops.boxes.
batched_nms`` for detection and ``torchvision.transforms.functional`` for ``extract_face`` (unused
here), so we load that one file by path with a tiny stub ``torchvision`` placed in ``sys.modules``
while it is imported, then take the stub out again (and a stub ``PIL`` if Pillow is missing;
detection never touches it).

The stub's ``batched_nms`` follows torchvision's definition: per-group greedy NMS over boxes
sorted by descending score (stable), IoU without the +1 pixel convention, suppress IoU > threshold.
It is written separately from ``ugotme.export.models.mtcnn_torch.nms`` so that the reference does not
share our code.
"""

from __future__ import annotations

import importlib.util
import sys
import types
from pathlib import Path

import numpy as np
import torch

from ugotme.export.models.mtcnn_nets import load_mtcnn_nets, mtcnn_weights_dir
from ugotme.runtime.bundle.manifest import DetectorConfig


def _nms(boxes: torch.Tensor, scores: torch.Tensor, iou_threshold: float) -> torch.Tensor:
    order = torch.sort(scores, descending=True, stable=True).indices.tolist()
    b = boxes.tolist()
    keep: list[int] = []
    for i in order:
        x1, y1, x2, y2 = b[i]
        area_i = (x2 - x1) * (y2 - y1)
        ok = True
        for k in keep:
            a1, b1, a2, b2 = b[k]
            iw = max(0.0, min(x2, a2) - max(x1, a1))
            ih = max(0.0, min(y2, b2) - max(y1, b1))
            inter = iw * ih
            union = area_i + (a2 - a1) * (b2 - b1) - inter
            if union > 0 and inter / union > iou_threshold:
                ok = False
                break
        if ok:
            keep.append(i)
    return torch.tensor(keep, dtype=torch.long)


def _batched_nms(boxes: torch.Tensor, scores: torch.Tensor, idxs: torch.Tensor,
                 iou_threshold: float) -> torch.Tensor:
    if boxes.numel() == 0:
        return torch.zeros(0, dtype=torch.long)
    # Same trick as torchvision: shift each group so that groups never overlap.
    offsets = idxs.to(boxes) * (boxes.max() + 1)
    return _nms(boxes + offsets[:, None], scores, iou_threshold)


def _stub_torchvision() -> dict[str, types.ModuleType]:
    tv = types.ModuleType("torchvision")
    ops = types.ModuleType("torchvision.ops")
    ops_boxes = types.ModuleType("torchvision.ops.boxes")
    ops_boxes.batched_nms = _batched_nms  # type: ignore[attr-defined]
    transforms = types.ModuleType("torchvision.transforms")
    functional = types.ModuleType("torchvision.transforms.functional")
    tv.ops, ops.boxes = ops, ops_boxes  # type: ignore[attr-defined]
    tv.transforms, transforms.functional = transforms, functional  # type: ignore[attr-defined]
    stubs = {"torchvision": tv, "torchvision.ops": ops, "torchvision.ops.boxes": ops_boxes,
             "torchvision.transforms": transforms, "torchvision.transforms.functional": functional}
    if importlib.util.find_spec("PIL") is None:  # Pillow normally comes with scikit-image
        pil = types.ModuleType("PIL")
        pil.Image = types.ModuleType("PIL.Image")  # type: ignore[attr-defined]
        stubs |= {"PIL": pil, "PIL.Image": pil.Image}  # type: ignore[attr-defined]
    return stubs


def load_detect_face_module() -> types.ModuleType:
    """facenet-pytorch's ``models/utils/detect_face.py`` loaded by file path."""
    path = Path(mtcnn_weights_dir()).parent / "models" / "utils" / "detect_face.py"
    stubs = _stub_torchvision()
    saved = {name: sys.modules.get(name) for name in stubs}
    sys.modules.update(stubs)
    try:
        spec = importlib.util.spec_from_file_location("_facenet_detect_face", path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)  # type: ignore[union-attr]
    finally:
        for name, old in saved.items():
            if old is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = old
    return module


class FacenetReference:
    """facenet-pytorch's detection (``detect_face`` + ``MTCNN.detect``'s largest-first order)."""

    def __init__(self, nets=None, config: DetectorConfig | None = None) -> None:
        self.module = load_detect_face_module()
        self.pnet, self.rnet, self.onet = nets if nets is not None else load_mtcnn_nets()
        self.config = config or DetectorConfig()

    def detect(self, image_rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(H, W, 3) uint8 RGB -> boxes (N, 4), probs (N,), landmarks (N, 5, 2); largest first."""
        cfg = self.config
        with torch.no_grad():
            batch_boxes, batch_points = self.module.detect_face(
                image_rgb, cfg.min_face_size, self.pnet, self.rnet, self.onet,
                list(cfg.thresholds), cfg.scale_factor, torch.device("cpu"))
        box = np.asarray(batch_boxes[0], dtype=np.float32).reshape(-1, 5)
        points = np.asarray(batch_points[0], dtype=np.float32).reshape(-1, 5, 2)
        order = np.argsort((box[:, 2] - box[:, 0]) * (box[:, 3] - box[:, 1]))[::-1]
        return box[order, :4], box[order, 4], points[order]


def load_facenet_nets() -> tuple[torch.nn.Module, torch.nn.Module, torch.nn.Module]:
    """facenet-pytorch's OWN PNet, RNet, ONet classes (``models/mtcnn.py`` loaded by path, with
    its pretrained weights), to check that our nets compute the same thing."""
    models_dir = Path(mtcnn_weights_dir()).parent / "models"
    pkg_name = "_facenet_models"
    pkg = types.ModuleType(pkg_name)
    pkg.__path__ = [str(models_dir)]  # type: ignore[attr-defined]
    utils = types.ModuleType(pkg_name + ".utils")
    utils.__path__ = [str(models_dir / "utils")]  # type: ignore[attr-defined]
    added = {pkg_name: pkg, pkg_name + ".utils": utils,
             pkg_name + ".utils.detect_face": load_detect_face_module()}
    sys.modules.update(added)
    try:
        spec = importlib.util.spec_from_file_location(pkg_name + ".mtcnn", models_dir / "mtcnn.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module
        spec.loader.exec_module(module)  # type: ignore[union-attr]
        nets = (module.PNet(), module.RNet(), module.ONet())
    finally:
        for name in (*added, pkg_name + ".mtcnn"):
            sys.modules.pop(name, None)
    return tuple(n.eval() for n in nets)  # type: ignore[return-value]


def composed_scene() -> np.ndarray:
    """(480, 800, 3) uint8 RGB: the astronaut's head on a gradient canvas, centred, plus three
    smaller copies (0.6x, 0.45x, 0.35x) towards the sides as distractor faces."""
    import cv2
    from skimage import data

    head = np.ascontiguousarray(data.astronaut()[20:260, 120:340])  # 240 x 220, face in it
    canvas = np.empty((480, 800, 3), np.uint8)
    canvas[:] = np.linspace(40, 200, 800).astype(np.uint8)[None, :, None]
    canvas[120:360, 290:510] = head
    for x, y, s in ((40, 60, 0.45), (640, 300, 0.35), (60, 330, 0.6)):
        small = cv2.resize(head, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        canvas[y:y + small.shape[0], x:x + small.shape[1]] = small
    return canvas
