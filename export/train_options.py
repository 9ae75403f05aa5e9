"""What a training run depends on: ``TrainOptions`` and the presets."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ugotme.runtime.errors import UGotMeError

__all__ = ["TrainError", "TrainOptions", "PRESETS", "options_for_preset"]


class TrainError(UGotMeError, ValueError):
    """Training cannot start or continue (bad options, missing data, a state file that does not fit)."""


@dataclass
class TrainOptions:
    """Everything a run depends on (recorded in the checkpoint and the state file)."""

    meld_dir: str
    text_encoder_dir: str
    out: str
    faces_dir: str = ""  # "" -> text only (face mask all zero); else <dir>/{train,dev}/<clip>.npz
    preset: str = "cpu"
    epochs: int = 6
    batch_size: int = 32
    accumulation: int = 1
    lr: float = 3e-5  # pretrained parameters (text encoder, face encoder)
    lr_new: float = 3e-4  # new layers (fusion head)
    weight_decay: float = 0.05
    warmup: float = 0.02  # fraction of the optimizer steps
    grad_clip: float = 10.0
    seed: int = 42
    train_text_layers: int = 2  # top N text-encoder layers trained; -1 = all (no cache)
    train_face_encoder: bool = False
    variant: str = "masked"
    padding: str = "dynamic"  # "dynamic" (batch longest) | "exact" (max_tokens, max_frames)
    hidden: int = 256
    heads: int = 8
    ffn: int = 1024
    vision_layers: int = 2
    cross_layers: int = 2
    dropout: float = 0.1
    max_tokens: int = 256
    max_frames: int = 100
    context_turns: int = 8
    limit_dialogues: int = 0  # >0: first N dialogues of each split (tests, smoke runs)
    threads: int = 2  # torch intra-op threads; 1 is faster than 2 on a loaded 2-core machine
    bf16: bool = False  # bfloat16 autocast for matmuls (fp32 master weights); fast with AMX/AVX512-BF16
    log_every: int = 50  # optimizer steps between progress lines
    resume: bool = False
    stop_after_epochs: int = 0  # >0: stop after this many epochs (an interruption; --resume goes on)
    # >=2: after the last epoch, also try the mean of the trained weights at the ends of the last N
    # epochs (all of them when fewer; checkpoint averaging); kept when its dev weighted-F1 beats the
    # best single epoch.
    average_last: int = 0
    command: str = ""  # the command line that started the run, recorded for the model card

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or self.accumulation < 1:
            raise TrainError("epochs, batch_size and accumulation must be >= 1")
        if not 0.0 <= self.warmup < 1.0:
            raise TrainError(f"warmup {self.warmup} must be a fraction in [0, 1)")
        if self.padding not in ("dynamic", "exact"):
            raise TrainError(f"padding {self.padding!r} not in ('dynamic', 'exact')")
        if self.variant == "reference" and self.padding != "exact":
            raise TrainError("the reference variant depends on padding: train it with padding='exact'")
        if self.average_last < 0 or self.average_last == 1:
            raise TrainError(f"average_last {self.average_last} must be 0 (off) or >= 2")

    @property
    def averaged_epochs(self) -> int:
        """How many final epochs checkpoint averaging uses (0: off; a 1-epoch run has none)."""
        n = min(self.average_last, self.epochs)
        return n if n >= 2 else 0


PRESETS: dict[str, dict[str, Any]] = {
    # DESIGN.md section 2, the reference training recipe.
    "paper": dict(epochs=20, batch_size=16, accumulation=2, lr=4e-7, lr_new=4e-7, weight_decay=0.05,
                  warmup=0.02, grad_clip=10.0, train_text_layers=-1, train_face_encoder=True,
                  variant="reference", padding="exact", hidden=768, heads=12, ffn=3072,
                  vision_layers=2, cross_layers=2, dropout=0.1, max_tokens=256, max_frames=100),
    # Two CPU cores: frozen encoder bottom (cached), narrow head, few epochs.
    "cpu": dict(epochs=3, batch_size=32, accumulation=1, lr=5e-5, lr_new=5e-4, weight_decay=0.05,
                warmup=0.05, grad_clip=10.0, train_text_layers=1, train_face_encoder=False,
                variant="masked", padding="dynamic", hidden=256, heads=8, ffn=512,
                vision_layers=2, cross_layers=2, dropout=0.1, max_tokens=256, max_frames=100,
                bf16=True, average_last=2),
}


def options_for_preset(preset: str, **overrides: Any) -> TrainOptions:
    """TrainOptions from a preset; ``overrides`` (not None) win over the preset's values."""
    if preset not in PRESETS:
        raise TrainError(f"preset {preset!r} not in {sorted(PRESETS)}")
    values = dict(PRESETS[preset])
    values.update({k: v for k, v in overrides.items() if v is not None})
    return TrainOptions(preset=preset, **values)
