"""VL2E (vision-language to emotion), faithful to the paper's reference model, and its fusion head.

``VL2E`` holds the reference checkpoint's top-level submodules under their reference names, in the
reference order: ``text_linear``, ``vision_linear``, ``vision_utt_transformer``, ``cm_tv_transformer``,
``additive_attn``, ``classifier``, ``context_encoder`` (a Hugging Face text encoder without pooler) and
``vision_encoder`` (InceptionResnetV1 without its classification ``logits`` layer).

Two variants share one parameter layout:
  "reference": the reference forward, quirks included: the cross-modal module has no key-padding
      mask, so padded text states and padded frame slots (which carry the ``vision_linear`` bias)
      change the logits. Reproducing reference logits needs exactly ``text_max_tokens`` tokens and
      ``max_frames`` frame slots.
  "masked": ours: key-padding masks in the cross-modal attention too, so the logits do not depend on
      how much padding there is (dynamic lengths are exact).

``VL2EFusion`` is a view over a VL2E's fusion submodules (same parameter objects), exported to ONNX as
graph ``fusion``: text encoder states + face embeddings -> logits.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from typing import Any, Optional

import torch
from torch import nn

from ugotme.runtime.bundle.manifest import LABELS

from ugotme.export.models.vl2e_layers import (AdditiveAttention, CrossModalTransformer, VisionTransformer,
                                              vision_additive_mask)

log = logging.getLogger(__name__)

VARIANTS: tuple[str, ...] = ("reference", "masked")
ACTIVATIONS: tuple[str, ...] = ("gelu", "relu")


@dataclass(frozen=True)
class VL2EConfig:
    """Sizes of a VL2E model; stored in our checkpoints (``dataclasses.asdict`` is plain JSON data).

    Defaults are the paper's (RoBERTa-large text encoder); ``text_encoder_config`` is the Hugging Face
    ``config.to_dict()`` of the text encoder, so a checkpoint describes itself. Fusion sizes may be
    smaller (``hidden``, ``heads``, ``ffn``, layer counts) for CPU training.
    """

    variant: str = "reference"  # "reference" | "masked"
    text_hidden: int = 1024  # text encoder hidden size (1024 RoBERTa-large, 384 MiniLM)
    face_dim: int = 512  # face-encoder embedding size
    hidden: int = 768  # fusion width
    heads: int = 12  # attention heads of the vision and the cross-modal transformers
    ffn: int = 3072  # feed-forward width of both transformers
    vision_layers: int = 2
    cross_layers: int = 2
    max_frames: int = 100  # frame slots (learned vision positions)
    num_labels: int = len(LABELS)
    dropout: float = 0.1
    text_max_tokens: int = 256
    pad_id: int = 1  # text padding id; the text mask is ids != pad_id
    cross_activation: str = "gelu"  # fc1 activation of the cross-modal layers (reference: GELU)
    text_encoder_config: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"variant {self.variant!r} not in {VARIANTS}")
        if self.cross_activation not in ACTIVATIONS:
            raise ValueError(f"cross_activation {self.cross_activation!r} not in {ACTIVATIONS}")
        for name in ("text_hidden", "face_dim", "hidden", "heads", "ffn", "max_frames", "num_labels",
                     "text_max_tokens"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.hidden % self.heads:
            raise ValueError(f"hidden {self.hidden} is not a multiple of heads {self.heads}")
        if self.hidden < 4:
            raise ValueError("hidden must be at least 4 (sinusoidal positions)")
        hf_hidden = self.text_encoder_config.get("hidden_size")
        if hf_hidden is not None and hf_hidden != self.text_hidden:
            raise ValueError(f"text_hidden {self.text_hidden} differs from the text encoder "
                             f"config's hidden_size {hf_hidden}")

    @classmethod
    def for_text_encoder(cls, text_config: Any, **overrides: Any) -> "VL2EConfig":
        """Config whose text side follows a Hugging Face config (``PretrainedConfig`` or its dict)."""
        data = text_config if isinstance(text_config, dict) else text_config.to_dict()
        pad = data.get("pad_token_id")
        kwargs: dict[str, Any] = {"text_hidden": int(data["hidden_size"]),
                                  "pad_id": int(pad) if pad is not None else 0,
                                  "text_encoder_config": dict(data)}
        kwargs.update(overrides)
        return cls(**kwargs)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "VL2EConfig":
        """Strict inverse of ``dataclasses.asdict`` (unknown keys are an error)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown VL2EConfig keys {unknown}")
        return cls(**data)

    def replace(self, **changes: Any) -> "VL2EConfig":
        return dataclasses.replace(self, **changes)


def build_text_encoder(text_encoder_config: dict[str, Any]) -> nn.Module:
    """A randomly initialised Hugging Face encoder from a stored ``config.to_dict()`` (no pooler)."""
    from transformers import AutoConfig, AutoModel

    if not text_encoder_config:
        raise ValueError("VL2EConfig.text_encoder_config is empty: the text encoder cannot be built "
                         "(use VL2EConfig.for_text_encoder(hf_config))")
    data = dict(text_encoder_config)
    model_type = data.pop("model_type", None)
    if not model_type:
        raise ValueError("text_encoder_config has no 'model_type'")
    for key in ("transformers_version", "_name_or_path", "architectures"):
        data.pop(key, None)
    hf_config = AutoConfig.for_model(model_type, **data)
    # Eager attention: plain matmul/softmax ops, the same numbers as the reference and exportable.
    model = AutoModel.from_config(hf_config, attn_implementation="eager")
    if getattr(model, "pooler", None) is not None:
        model.pooler = None  # unused by VL2E (all token states are used)
    return model


def build_face_encoder() -> nn.Module:
    """InceptionResnetV1 (facenet-pytorch layout) producing L2-normalised 512-d embeddings."""
    from ugotme.export.models.inception_resnet_v1 import InceptionResnetV1

    return InceptionResnetV1()


def _init_fusion(module: nn.Module) -> None:
    """Reference initialisation: xavier-uniform for every >1-d ``weight``, zero biases."""
    for m in module.modules():
        weight = getattr(m, "weight", None)
        if isinstance(weight, nn.Parameter) and weight.dim() > 1:
            nn.init.xavier_uniform_(weight)
            bias = getattr(m, "bias", None)
            if isinstance(bias, nn.Parameter):
                nn.init.zeros_(bias)


class VL2E(nn.Module):
    """The whole model: token ids + face crops -> 7 emotion logits (label order ``LABELS``)."""

    def __init__(self, config: VL2EConfig, *, face_encoder: Optional[nn.Module] = None,
                 text_encoder: Optional[nn.Module] = None) -> None:
        """``face_encoder``/``text_encoder`` replace the built ones (tests, or pretrained weights
        loaded by the caller); they must map faces (N, 3, 160, 160) -> (N, face_dim) and
        (ids, attention_mask) -> ``.last_hidden_state`` (B, T, text_hidden). A given text encoder's
        ``pooler`` is removed (unused; the reference state dict drops it too)."""
        super().__init__()
        c = config
        self.config = c
        # Registration order = the reference state-dict order.
        self.text_linear = nn.Linear(c.text_hidden, c.hidden)
        self.vision_linear = nn.Linear(c.face_dim, c.hidden)
        self.vision_utt_transformer = VisionTransformer(c.hidden, c.heads, c.ffn, c.vision_layers,
                                                        c.max_frames, c.dropout)
        self.cm_tv_transformer = CrossModalTransformer(c.hidden, c.heads, c.ffn, c.cross_layers,
                                                       c.dropout, c.cross_activation)
        self.additive_attn = AdditiveAttention(c.hidden, c.hidden)
        self.dropout = nn.Dropout(c.dropout)
        self.classifier = nn.Linear(c.hidden, c.num_labels)
        for m in (self.text_linear, self.vision_linear, self.vision_utt_transformer,
                  self.cm_tv_transformer, self.additive_attn, self.classifier):
            _init_fusion(m)
        if text_encoder is None:
            text_encoder = build_text_encoder(c.text_encoder_config)
        elif getattr(text_encoder, "pooler", None) is not None:
            text_encoder.pooler = None  # VL2E uses all token states; the reference drops the pooler
        self.context_encoder = text_encoder
        self.vision_encoder = face_encoder if face_encoder is not None else build_face_encoder()

    # --- the pieces the runtime runs separately --------------------------------------------------

    def text_states(self, input_ids: torch.Tensor, attention_mask: torch.Tensor) -> torch.Tensor:
        """input_ids, attention_mask (B, T) int64 -> all token states (B, T, text_hidden) float32
        (raw encoder output, before ``text_linear``)."""
        out = self.context_encoder(input_ids=input_ids, attention_mask=attention_mask)
        return out.last_hidden_state

    def face_embeddings(self, faces: torch.Tensor) -> torch.Tensor:
        """faces (N, 3, 160, 160) float32 in [-1, 1] (see FacePreprocess) -> (N, face_dim)."""
        return self.vision_encoder(faces)

    def fusion(self) -> "VL2EFusion":
        return VL2EFusion(self)

    # --- the reference forward -------------------------------------------------------------------

    def forward(self, text_input_ids: torch.Tensor, vision_inputs: torch.Tensor,
                vision_mask: torch.Tensor) -> torch.Tensor:
        """text_input_ids (B, T) int64 (pad = ``pad_id``), vision_inputs (B, F, 3, 160, 160) float32,
        vision_mask (B, F) int64 0/1 -> logits (B, num_labels) float32.

        Only real frames are encoded; their embeddings are scattered into zeros, so padded slots
        reach ``vision_linear`` as zero vectors (its bias), as in the reference.
        """
        if text_input_ids.dim() != 2 or vision_inputs.dim() != 5 or vision_mask.dim() != 2:
            raise ValueError(f"expected ids (B, T), faces (B, F, 3, H, W), mask (B, F); got "
                             f"{tuple(text_input_ids.shape)}, {tuple(vision_inputs.shape)}, "
                             f"{tuple(vision_mask.shape)}")
        b, f = vision_mask.shape
        if vision_inputs.shape[:2] != (b, f) or text_input_ids.shape[0] != b:
            raise ValueError("batch/frame dimensions of ids, faces and mask disagree")
        if f > self.config.max_frames:
            raise ValueError(f"{f} frame slots exceed max_frames {self.config.max_frames}")
        text_mask = (text_input_ids != self.config.pad_id).long()
        states = self.text_states(text_input_ids, text_mask)
        flat = vision_inputs.reshape(b * f, *vision_inputs.shape[2:])
        real = vision_mask.reshape(b * f) > 0
        embeddings = states.new_zeros(b * f, self.config.face_dim)
        if bool(real.any()):
            embeddings[real] = self.face_embeddings(flat[real]).to(embeddings.dtype)
        return VL2EFusion(self)(states, text_mask, embeddings.view(b, f, -1), vision_mask)


class VL2EFusion(nn.Module):
    """The fusion head of a VL2E, sharing its parameters (no copies): exported as graph ``fusion``."""

    def __init__(self, model: VL2E) -> None:
        super().__init__()
        self.config = model.config
        self.masked = model.config.variant == "masked"
        self.text_linear = model.text_linear
        self.vision_linear = model.vision_linear
        self.vision_utt_transformer = model.vision_utt_transformer
        self.cm_tv_transformer = model.cm_tv_transformer
        self.additive_attn = model.additive_attn
        self.dropout = model.dropout
        self.classifier = model.classifier

    def forward(self, text_states: torch.Tensor, text_mask: torch.Tensor,
                face_embeddings: torch.Tensor, face_mask: torch.Tensor) -> torch.Tensor:
        """text_states (B, T, text_hidden) float32 (raw encoder states), text_mask (B, T) int64 0/1,
        face_embeddings (B, F, face_dim) float32, face_mask (B, F) int64 0/1 (F <= max_frames)
        -> logits (B, num_labels) float32. Padded face slots are zeroed here, whatever they hold."""
        real_faces = (face_mask > 0).unsqueeze(-1)
        faces = torch.where(real_faces, face_embeddings, torch.zeros_like(face_embeddings))
        text = self.text_linear(text_states)
        vision = self.vision_utt_transformer(self.vision_linear(faces),
                                             vision_additive_mask(face_mask))
        # One shared module for both directions; the reference passes no key-padding mask.
        text_vision = self.cm_tv_transformer(text, vision, face_mask if self.masked else None)
        vision_text = self.cm_tv_transformer(vision, text, text_mask if self.masked else None)
        feats = torch.cat([text_vision, vision_text], dim=1)
        mask = torch.cat([text_mask, face_mask], dim=1)
        pooled = self.additive_attn(feats, mask)
        return self.classifier(self.dropout(pooled))
