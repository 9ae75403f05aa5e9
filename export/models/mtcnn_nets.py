"""MTCNN P-, R- and O-Net as PyTorch modules whose state dicts load facenet-pytorch's weights.

The weights are the ones shipped in the facenet-pytorch wheel (``facenet_pytorch/data/*.pt``,
plain ``OrderedDict`` of tensors). The package itself is never imported: its ``__init__`` pulls in
torchvision, which is not installable beside our torch. We only locate its folder.

All three nets take crops normalised as ``(rgb - 127.5) * 0.0078125`` (RGB, float32, NCHW).
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import logging
from pathlib import Path

import torch
from torch import nn

from ugotme.runtime.errors import UGotMeError

log = logging.getLogger(__name__)

WEIGHTS_PACKAGE = "facenet_pytorch"
WEIGHTS_DISTRIBUTION = "facenet-pytorch"
WEIGHT_FILES = {"pnet": "pnet.pt", "rnet": "rnet.pt", "onet": "onet.pt"}


class WeightsNotFoundError(UGotMeError, FileNotFoundError):
    """The facenet-pytorch wheel (or one of its weight files) is not installed."""


def mtcnn_weights_dir() -> Path:
    """The ``data`` folder of the installed facenet-pytorch wheel, found without importing it."""
    candidates: list[Path] = []
    spec = importlib.util.find_spec(WEIGHTS_PACKAGE)
    if spec is not None and spec.submodule_search_locations:
        candidates += [Path(p) / "data" for p in spec.submodule_search_locations]
    try:
        dist = importlib.metadata.distribution(WEIGHTS_DISTRIBUTION)
        candidates.append(Path(dist.locate_file(WEIGHTS_PACKAGE)) / "data")
    except importlib.metadata.PackageNotFoundError:
        pass
    for folder in candidates:
        if all((folder / f).is_file() for f in WEIGHT_FILES.values()):
            return folder
    raise WeightsNotFoundError(
        "MTCNN weights not found: install the facenet-pytorch wheel without its dependencies "
        "(`pip install --no-deps facenet-pytorch==2.6.0`); looked in "
        + (", ".join(str(c) for c in candidates) or "nothing (package not installed)"))


class PNet(nn.Module):
    """Proposal net, fully convolutional.

    forward: (1, 3, H, W) float32 normalised RGB -> reg (1, 4, h, w), prob (1, 2, h, w) with
    h = ceil((H - 2) / 2) - 4 and prob a softmax over the channel axis (index 1 = face).
    """

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 10, kernel_size=3)
        self.prelu1 = nn.PReLU(10)
        self.pool1 = nn.MaxPool2d(2, 2, ceil_mode=True)
        self.conv2 = nn.Conv2d(10, 16, kernel_size=3)
        self.prelu2 = nn.PReLU(16)
        self.conv3 = nn.Conv2d(16, 32, kernel_size=3)
        self.prelu3 = nn.PReLU(32)
        self.conv4_1 = nn.Conv2d(32, 2, kernel_size=1)  # face / not-face logits
        self.conv4_2 = nn.Conv2d(32, 4, kernel_size=1)  # box regression

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.pool1(self.prelu1(self.conv1(x)))
        x = self.prelu3(self.conv3(self.prelu2(self.conv2(x))))
        return self.conv4_2(x), torch.softmax(self.conv4_1(x), dim=1)


def _flatten_whc(x: torch.Tensor) -> torch.Tensor:
    """(N, C, H, W) -> (N, W*H*C) in (W, H, C) order: the dense layers were converted from a
    Caffe/TF layout that flattens width-major, so this order is part of the weights."""
    return x.permute(0, 3, 2, 1).reshape(x.shape[0], -1)


class RNet(nn.Module):
    """Refinement net. forward: (N, 3, 24, 24) -> reg (N, 4), prob (N, 2) (softmax, index 1 = face)."""

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 28, kernel_size=3)
        self.prelu1 = nn.PReLU(28)
        self.pool1 = nn.MaxPool2d(3, 2, ceil_mode=True)
        self.conv2 = nn.Conv2d(28, 48, kernel_size=3)
        self.prelu2 = nn.PReLU(48)
        self.pool2 = nn.MaxPool2d(3, 2, ceil_mode=True)
        self.conv3 = nn.Conv2d(48, 64, kernel_size=2)
        self.prelu3 = nn.PReLU(64)
        self.dense4 = nn.Linear(3 * 3 * 64, 128)
        self.prelu4 = nn.PReLU(128)
        self.dense5_1 = nn.Linear(128, 2)
        self.dense5_2 = nn.Linear(128, 4)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.pool1(self.prelu1(self.conv1(x)))
        x = self.pool2(self.prelu2(self.conv2(x)))
        x = self.prelu3(self.conv3(x))
        x = self.prelu4(self.dense4(_flatten_whc(x)))
        return self.dense5_2(x), torch.softmax(self.dense5_1(x), dim=1)


class ONet(nn.Module):
    """Output net. forward: (N, 3, 48, 48) -> reg (N, 4), landmarks (N, 10), prob (N, 2).

    landmarks are 5 x-coordinates then 5 y-coordinates, relative to the crop (0..1).
    """

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 32, kernel_size=3)
        self.prelu1 = nn.PReLU(32)
        self.pool1 = nn.MaxPool2d(3, 2, ceil_mode=True)
        self.conv2 = nn.Conv2d(32, 64, kernel_size=3)
        self.prelu2 = nn.PReLU(64)
        self.pool2 = nn.MaxPool2d(3, 2, ceil_mode=True)
        self.conv3 = nn.Conv2d(64, 64, kernel_size=3)
        self.prelu3 = nn.PReLU(64)
        self.pool3 = nn.MaxPool2d(2, 2, ceil_mode=True)
        self.conv4 = nn.Conv2d(64, 128, kernel_size=2)
        self.prelu4 = nn.PReLU(128)
        self.dense5 = nn.Linear(3 * 3 * 128, 256)
        self.prelu5 = nn.PReLU(256)
        self.dense6_1 = nn.Linear(256, 2)
        self.dense6_2 = nn.Linear(256, 4)
        self.dense6_3 = nn.Linear(256, 10)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = self.pool1(self.prelu1(self.conv1(x)))
        x = self.pool2(self.prelu2(self.conv2(x)))
        x = self.pool3(self.prelu3(self.conv3(x)))
        x = self.prelu4(self.conv4(x))
        x = self.prelu5(self.dense5(_flatten_whc(x)))
        return self.dense6_2(x), self.dense6_3(x), torch.softmax(self.dense6_1(x), dim=1)


def _load(net: nn.Module, path: Path) -> nn.Module:
    state = torch.load(path, map_location="cpu", weights_only=True)
    net.load_state_dict(state, strict=True)
    return net.eval()


def load_mtcnn_nets(weights_dir: Path | None = None) -> tuple[PNet, RNet, ONet]:
    """The three nets with facenet-pytorch's trained weights, in eval mode (strict key match)."""
    folder = Path(weights_dir) if weights_dir is not None else mtcnn_weights_dir()
    nets = (PNet(), RNet(), ONet())
    for net, key in zip(nets, ("pnet", "rnet", "onet")):
        path = folder / WEIGHT_FILES[key]
        if not path.is_file():
            raise WeightsNotFoundError(f"{path}: MTCNN weight file missing")
        _load(net, path)
    log.debug("loaded MTCNN weights from %s", folder)
    return nets  # type: ignore[return-value]


def weights_source() -> str:
    """Where the weights came from, in words (for the manifest)."""
    try:
        version = importlib.metadata.version(WEIGHTS_DISTRIBUTION)
    except importlib.metadata.PackageNotFoundError:
        version = "unknown version"
    return f"facenet-pytorch {version} wheel, facenet_pytorch/data/{{pnet,rnet,onet}}.pt (MTCNN, trained)"
