"""InceptionResnetV1 face encoder with facenet-pytorch's state-dict layout (our code).

The layout (module names, shapes, BatchNorm eps 0.001) is the one of facenet-pytorch's
``InceptionResnetV1``, which the VL2E reference embeds as ``vision_encoder`` (keys listed in
``shared/reference/vl2e_reference_state_dict.tsv``), so its checkpoints and facenet-pytorch's
released VGGFace2 / CASIA-WebFace weights load strictly.

forward: faces (N, 3, 160, 160) float32 RGB in [-1, 1] ((x - 127.5) / 128) -> (N, 512) float32,
L2-normalised. The optional ``logits`` layer (512 -> classes, 10,575 in the reference
checkpoint) is kept only so that such checkpoints load; forward never uses it.
"""

from __future__ import annotations

import logging
import pickle  # only for its exception type: torch.load reports unreadable files with it
from pathlib import Path
from typing import Mapping

import torch
import torch.nn.functional as F
from torch import nn

from ugotme.runtime.errors import UGotMeError

log = logging.getLogger(__name__)

EMBEDDING_DIM = 512
REFERENCE_CLASSES = 10575  # CASIA-WebFace identities: the reference checkpoint's logits layer
BN_EPS = 0.001  # TensorFlow's value, kept by the converted weights


class WeightsFormatError(UGotMeError, ValueError):
    """A face-encoder weight file is unreadable or its keys/shapes do not match the model."""


class BasicConv2d(nn.Module):
    """Conv (no bias) -> BatchNorm (eps 0.001) -> ReLU."""

    def __init__(self, cin: int, cout: int, kernel: int | tuple[int, int], stride: int = 1,
                 padding: int | tuple[int, int] = 0) -> None:
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, kernel, stride=stride, padding=padding, bias=False)
        self.bn = nn.BatchNorm2d(cout, eps=BN_EPS, momentum=0.1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.bn(self.conv(x)))


def _chain(*layers: nn.Module) -> nn.Sequential:
    return nn.Sequential(*layers)


class ResidualInception(nn.Module):
    """Parallel branches, concatenated, 1x1 conv back to ``channels``, scaled residual, ReLU.

    Branches are stored as ``branch0``, ``branch1``, ... and the projection as ``conv2d`` (the
    checkpoint's names).
    """

    def __init__(self, channels: int, branches: list[nn.Module], concat: int, scale: float,
                 relu: bool = True) -> None:
        super().__init__()
        self.n_branches = len(branches)
        for i, branch in enumerate(branches):
            self.add_module(f"branch{i}", branch)
        self.conv2d = nn.Conv2d(concat, channels, kernel_size=1)
        self.scale = scale
        self.relu = relu

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        parts = [getattr(self, f"branch{i}")(x) for i in range(self.n_branches)]
        out = self.conv2d(torch.cat(parts, 1)) * self.scale + x
        return F.relu(out) if self.relu else out


def block35(scale: float = 0.17) -> ResidualInception:
    """Inception-ResNet-A on 256 channels (35x35 in the original 299 px net, 17x17 here)."""
    return ResidualInception(256, [
        BasicConv2d(256, 32, 1),
        _chain(BasicConv2d(256, 32, 1), BasicConv2d(32, 32, 3, padding=1)),
        _chain(BasicConv2d(256, 32, 1), BasicConv2d(32, 32, 3, padding=1), BasicConv2d(32, 32, 3, padding=1)),
    ], concat=96, scale=scale)


def block17(scale: float = 0.10) -> ResidualInception:
    """Inception-ResNet-B on 896 channels with factorised 1x7 / 7x1 convolutions."""
    return ResidualInception(896, [
        BasicConv2d(896, 128, 1),
        _chain(BasicConv2d(896, 128, 1), BasicConv2d(128, 128, (1, 7), padding=(0, 3)),
               BasicConv2d(128, 128, (7, 1), padding=(3, 0))),
    ], concat=256, scale=scale)


def block8(scale: float = 0.20, relu: bool = True) -> ResidualInception:
    """Inception-ResNet-C on 1792 channels with factorised 1x3 / 3x1 convolutions."""
    return ResidualInception(1792, [
        BasicConv2d(1792, 192, 1),
        _chain(BasicConv2d(1792, 192, 1), BasicConv2d(192, 192, (1, 3), padding=(0, 1)),
               BasicConv2d(192, 192, (3, 1), padding=(1, 0))),
    ], concat=384, scale=scale, relu=relu)


class Reduction(nn.Module):
    """Strided branches plus a 3x3/2 max-pool, concatenated (mixed_6a, mixed_7a)."""

    def __init__(self, branches: list[nn.Module]) -> None:
        super().__init__()
        self.n_branches = len(branches) + 1
        for i, branch in enumerate(branches):
            self.add_module(f"branch{i}", branch)
        self.add_module(f"branch{len(branches)}", nn.MaxPool2d(3, stride=2))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([getattr(self, f"branch{i}")(x) for i in range(self.n_branches)], 1)


class InceptionResnetV1(nn.Module):
    """Face encoder: (N, 3, 160, 160) float32 RGB in [-1, 1] -> (N, 512) L2-normalised embeddings.

    ``num_classes``: add the (unused) ``logits`` layer so that checkpoints carrying one load
    strictly (the VL2E reference has 10,575 classes); None for none.
    """

    def __init__(self, num_classes: int | None = None, dropout_prob: float = 0.6) -> None:
        super().__init__()
        self.conv2d_1a = BasicConv2d(3, 32, 3, stride=2)
        self.conv2d_2a = BasicConv2d(32, 32, 3)
        self.conv2d_2b = BasicConv2d(32, 64, 3, padding=1)
        self.maxpool_3a = nn.MaxPool2d(3, stride=2)
        self.conv2d_3b = BasicConv2d(64, 80, 1)
        self.conv2d_4a = BasicConv2d(80, 192, 3)
        self.conv2d_4b = BasicConv2d(192, 256, 3, stride=2)
        self.repeat_1 = nn.Sequential(*[block35() for _ in range(5)])
        self.mixed_6a = Reduction([
            BasicConv2d(256, 384, 3, stride=2),
            _chain(BasicConv2d(256, 192, 1), BasicConv2d(192, 192, 3, padding=1),
                   BasicConv2d(192, 256, 3, stride=2)),
        ])
        self.repeat_2 = nn.Sequential(*[block17() for _ in range(10)])
        self.mixed_7a = Reduction([
            _chain(BasicConv2d(896, 256, 1), BasicConv2d(256, 384, 3, stride=2)),
            _chain(BasicConv2d(896, 256, 1), BasicConv2d(256, 256, 3, stride=2)),
            _chain(BasicConv2d(896, 256, 1), BasicConv2d(256, 256, 3, padding=1),
                   BasicConv2d(256, 256, 3, stride=2)),
        ])
        self.repeat_3 = nn.Sequential(*[block8() for _ in range(5)])
        self.block8 = block8(scale=1.0, relu=False)
        self.avgpool_1a = nn.AdaptiveAvgPool2d(1)
        self.dropout = nn.Dropout(dropout_prob)
        self.last_linear = nn.Linear(1792, EMBEDDING_DIM, bias=False)
        self.last_bn = nn.BatchNorm1d(EMBEDDING_DIM, eps=BN_EPS, momentum=0.1)
        self.logits = nn.Linear(EMBEDDING_DIM, num_classes) if num_classes else None

    def forward(self, faces: torch.Tensor) -> torch.Tensor:
        """faces (N, 3, 160, 160) float32 RGB in [-1, 1] -> (N, 512) float32, unit L2 norm."""
        x = self.conv2d_1a(faces)
        x = self.conv2d_2b(self.conv2d_2a(x))
        x = self.conv2d_4b(self.conv2d_4a(self.conv2d_3b(self.maxpool_3a(x))))
        x = self.repeat_3(self.mixed_7a(self.repeat_2(self.mixed_6a(self.repeat_1(x)))))
        x = self.avgpool_1a(self.block8(x))
        x = self.last_bn(self.last_linear(self.dropout(x).flatten(1)))
        return F.normalize(x, p=2, dim=1)


def _unwrap(state: object, path: Path) -> dict[str, torch.Tensor]:
    """A plain state dict from a facenet-style file, a ``{'model': ...}`` / ``{'state_dict': ...}``
    wrapper, or a VL2E state dict (its ``vision_encoder.`` rows)."""
    if isinstance(state, Mapping) and not all(isinstance(v, torch.Tensor) for v in state.values()):
        for key in ("model", "state_dict"):
            if isinstance(state.get(key), Mapping):
                state = state[key]
                break
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise WeightsFormatError(f"{path}: not a state dict of tensors")
    prefix = "vision_encoder."
    if any(k.startswith(prefix) for k in state):
        state = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
    return dict(state)


def load_face_encoder_weights(model: InceptionResnetV1, path: Path) -> InceptionResnetV1:
    """Load a user's face-encoder weights strictly into ``model`` (eval mode on return).

    Accepts facenet-pytorch's released files (VGGFace2 / CASIA-WebFace), a ``{'model': sd}``
    wrapper, or a VL2E checkpoint's ``vision_encoder.*`` rows. An unused ``logits`` layer in the
    file is dropped when ``model`` has none. Anything else that differs (missing or unexpected
    keys, shapes) raises WeightsFormatError naming the keys. The file is read with
    ``weights_only=True`` (no pickled objects).
    """
    path = Path(path)
    if not path.is_file():
        raise WeightsFormatError(f"{path}: face-encoder weight file not found")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, OSError, ValueError, EOFError, pickle.UnpicklingError) as exc:  # corrupt or pickled objects
        raise WeightsFormatError(f"{path}: cannot be read as tensors (weights_only=True): {exc}") from exc
    state = _unwrap(raw, path)
    if model.logits is None:
        dropped = [k for k in state if k.startswith("logits.")]
        for k in dropped:
            del state[k]
        if dropped:
            log.info("%s: dropped unused classifier rows %s", path.name, dropped)
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    bad_shape = sorted(k for k in set(own) & set(state) if own[k].shape != state[k].shape)
    if missing or unexpected or bad_shape:
        def few(keys: list[str]) -> str:
            return ", ".join(keys[:8]) + (f" (+{len(keys) - 8} more)" if len(keys) > 8 else "")
        raise WeightsFormatError(
            f"{path}: does not match InceptionResnetV1: missing [{few(missing)}], unexpected "
            f"[{few(unexpected)}], shape mismatch "
            f"[{few([f'{k} {tuple(state[k].shape)} != {tuple(own[k].shape)}' for k in bad_shape])}]")
    model.load_state_dict(state, strict=True)
    return model.eval()
