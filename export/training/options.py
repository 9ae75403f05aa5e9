"""What a training run depends on: ``TrainOptions``, the presets, and their plain-data record.

The model's architecture is one value, ``TrainOptions.model`` (a ``VL2EConfig``), set by the presets;
its text side (``TEXT_SIDE``: ``text_hidden``, ``pad_id``, ``text_encoder_config``) is not chosen by
options but taken from the text encoder and its tokenizer when the run starts.

Records (checkpoint ``extra["training"]["options"]``, the state file's ``options``) hold
``TrainOptions.to_dict()``: the options with ``"model"`` as the architecture fields
(``MODEL_FIELDS``). ``TrainOptions.from_dict`` reads those and the flat records of earlier runs
(``hidden``, ``heads``, ``ffn``, ``max_tokens``, ... beside the other options); an option newer
than a record reads as its default.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, Mapping

from ugotme.runtime.errors import UGotMeError

from ugotme.export.models.vl2e import VL2EConfig

__all__ = ["TrainError", "TrainOptions", "PRESETS", "options_for_preset", "MODEL_FIELDS", "TEXT_SIDE",
           "architecture", "describe_sizes"]

# VL2EConfig fields a run takes from its text encoder and tokenizer, not from options.
TEXT_SIDE: tuple[str, ...] = ("text_hidden", "pad_id", "text_encoder_config")
# VL2EConfig fields the options choose (the architecture).
MODEL_FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(VL2EConfig) if f.name not in TEXT_SIDE)
# Option names (the --max-tokens flag, flat records) that differ from their VL2EConfig field.
_MODEL_ALIASES: dict[str, str] = {"max_tokens": "text_max_tokens"}


class TrainError(UGotMeError, ValueError):
    """Training cannot start or continue (bad options, missing data, a state file that does not fit)."""


def architecture(cfg: VL2EConfig) -> dict[str, Any]:
    """The fields of ``cfg`` that options choose (``MODEL_FIELDS``), as keyword arguments."""
    return {name: getattr(cfg, name) for name in MODEL_FIELDS}


def describe_sizes(cfg: VL2EConfig) -> str:
    """'hidden 256, 8 heads, ffn 512, 2+2 layers': the fusion sizes of ``cfg`` in words."""
    return (f"hidden {cfg.hidden}, {cfg.heads} heads, ffn {cfg.ffn}, "
            f"{cfg.vision_layers}+{cfg.cross_layers} layers")


def _model_name(option: str) -> str:
    """The VL2EConfig field an option name stands for ('max_tokens' -> 'text_max_tokens')."""
    return _MODEL_ALIASES.get(option, option)


def _replace_model(cfg: VL2EConfig, changes: Mapping[str, Any]) -> VL2EConfig:
    """``cfg`` with architecture ``changes``; sizes VL2EConfig refuses are a TrainError."""
    if not changes:
        return cfg
    try:
        return cfg.replace(**changes)
    except (TypeError, ValueError) as exc:
        raise TrainError(f"model {dict(changes)}: {exc}") from exc


# The two presets' architectures (the paper's is VL2EConfig's defaults, spelled out).
_PAPER_MODEL = VL2EConfig(variant="reference", hidden=768, heads=12, ffn=3072, vision_layers=2, cross_layers=2,
                          dropout=0.1, max_frames=100, text_max_tokens=256)
_CPU_MODEL = VL2EConfig(variant="masked", hidden=256, heads=8, ffn=512, vision_layers=2, cross_layers=2,
                        dropout=0.1, max_frames=100, text_max_tokens=256)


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
    padding: str = "dynamic"  # "dynamic" (batch longest) | "exact" (text_max_tokens, max_frames)
    # The architecture (variant, fusion sizes, text_max_tokens, max_frames); its TEXT_SIDE fields
    # are replaced by the text encoder's and the tokenizer's when the run starts.
    model: VL2EConfig = field(default_factory=lambda: _CPU_MODEL)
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
        if not isinstance(self.model, VL2EConfig):
            raise TrainError(f"model must be a VL2EConfig, got {type(self.model).__name__} "
                             "(TrainOptions.from_dict reads records)")
        if self.epochs < 1 or self.batch_size < 1 or self.accumulation < 1:
            raise TrainError("epochs, batch_size and accumulation must be >= 1")
        if not 0.0 <= self.warmup < 1.0:
            raise TrainError(f"warmup {self.warmup} must be a fraction in [0, 1)")
        if self.padding not in ("dynamic", "exact"):
            raise TrainError(f"padding {self.padding!r} not in ('dynamic', 'exact')")
        if self.model.variant == "reference" and self.padding != "exact":
            raise TrainError("the reference variant depends on padding: train it with padding='exact'")
        if self.average_last < 0 or self.average_last == 1:
            raise TrainError(f"average_last {self.average_last} must be 0 (off) or >= 2")

    @property
    def averaged_epochs(self) -> int:
        """How many final epochs checkpoint averaging uses (0: off; a 1-epoch run has none)."""
        n = min(self.average_last, self.epochs)
        return n if n >= 2 else 0

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON data, as checkpoints and state files record the options (model: MODEL_FIELDS)."""
        data = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "model"}
        data["model"] = architecture(self.model)
        # JSON round trip: only plain types reach the files (weights_only loading refuses str subclasses).
        return json.loads(json.dumps(data))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "TrainOptions":
        """Options from a record (``to_dict``'s, or a flat one of an earlier run); unknown keys are
        ignored and options newer than the record read as their defaults."""
        values = dict(data)
        changes = {k: v for k, v in dict(values.pop("model", None) or {}).items() if k in MODEL_FIELDS}
        for key in list(values):
            if _model_name(key) in MODEL_FIELDS:  # a flat record: hidden, heads, max_tokens, ...
                changes.setdefault(_model_name(key), values.pop(key))
        names = {f.name for f in dataclasses.fields(cls)} - {"model"}
        try:  # the base model is the field's default: fields a record lacks read as their defaults
            return cls(model=_replace_model(_CPU_MODEL, changes),
                       **{k: v for k, v in values.items() if k in names})
        except TypeError as exc:
            raise TrainError(f"training options record: {exc}") from exc


PRESETS: dict[str, dict[str, Any]] = {
    # DESIGN.md section 2, the reference training recipe.
    "paper": dict(epochs=20, batch_size=16, accumulation=2, lr=4e-7, lr_new=4e-7, weight_decay=0.05,
                  warmup=0.02, grad_clip=10.0, train_text_layers=-1, train_face_encoder=True,
                  padding="exact", model=_PAPER_MODEL),
    # Two CPU cores: frozen encoder bottom (cached), narrow head, few epochs.
    "cpu": dict(epochs=3, batch_size=32, accumulation=1, lr=5e-5, lr_new=5e-4, weight_decay=0.05,
                warmup=0.05, grad_clip=10.0, train_text_layers=1, train_face_encoder=False,
                padding="dynamic", model=_CPU_MODEL, bf16=True, average_last=2),
}


def options_for_preset(preset: str, **overrides: Any) -> TrainOptions:
    """TrainOptions from a preset; ``overrides`` (not None) win over the preset's values.

    Architecture overrides are given by field name (``hidden=16``, ``ffn=32``, ``variant=...``;
    ``max_tokens`` for ``text_max_tokens``) and change the preset's ``model``; ``model=`` replaces it.
    """
    if preset not in PRESETS:
        raise TrainError(f"preset {preset!r} not in {sorted(PRESETS)}")
    values = dict(PRESETS[preset])
    given = {k: v for k, v in overrides.items() if v is not None}
    changes = {_model_name(k): given.pop(k) for k in list(given) if _model_name(k) in MODEL_FIELDS}
    values.update(given)
    values["model"] = _replace_model(values["model"], changes)
    return TrainOptions(preset=preset, **values)
