"""VL2E checkpoints: our self-describing format, and the paper's reference format, loaded strictly.

Our format (``save_checkpoint``) is a plain dict that ``torch.load(path, weights_only=True)`` reads::

    {"format": "ugotme-vl2e", "format_version": 1, "config": asdict(VL2EConfig),
     "model": state_dict, "extra": plain data}

The reference format is ``{"model": state_dict, ...}`` with the keys and shapes of
``shared/reference/vl2e_reference_state_dict.tsv``; the released files also pickle an omegaconf
config (``opt``) and the optimizer state. Tensors are read with ``weights_only=True``; a file that
needs arbitrary unpickling is refused unless the caller opts in (``allow_pickle=True``, CLI
``--trust-pickle``). The text encoder's Hugging Face config comes from the user's local model folder;
every other size is derived from tensor shapes. Loading is strict: every key is consumed (the unused
``vision_encoder.logits.*`` and ``context_encoder.pooler.*`` are dropped and listed), none is missing.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import pickle
import re
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional

import torch

from ugotme.runtime.errors import UGotMeError

from .vl2e import VARIANTS, VL2E, VL2EConfig

log = logging.getLogger(__name__)

FORMAT = "ugotme-vl2e"
FORMAT_VERSION = 1
FORMATS: tuple[str, ...] = ("auto", "ugotme", "reference")

# Reference keys that VL2E does not use: accepted and dropped (listed in dropped_keys).
DROPPED_PREFIXES: tuple[str, ...] = ("vision_encoder.logits.", "context_encoder.pooler.")
# Older transformers versions saved this buffer; it carries no weights.
DROPPED_KEYS: tuple[str, ...] = ("context_encoder.embeddings.position_ids",)
_SHOW = 10  # bad keys named in an error message


class CheckpointError(UGotMeError, ValueError):
    """A checkpoint is missing, unreadable, or does not match the model (the message says how)."""


@dataclass
class LoadedCheckpoint:
    model: VL2E  # in eval mode
    config: VL2EConfig
    fmt: str  # "ugotme" | "reference"
    dropped_keys: list[str] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)


def save_checkpoint(path: Path, model: VL2E, *, extra: Optional[dict[str, Any]] = None) -> None:
    """Write ``model`` in our format; ``extra`` must be plain JSON-like data (no objects)."""
    extra = dict(extra or {})
    try:
        json.dumps(extra)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint extra must be plain data (JSON-serialisable): {exc}") from exc
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": dataclasses.asdict(model.config),
        "model": {k: v.detach() for k, v in model.state_dict().items()},
        "extra": extra,
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)  # never leave a half-written checkpoint under the final name
    finally:
        tmp.unlink(missing_ok=True)
    log.info("saved VL2E checkpoint %s (%.1f MB)", path, path.stat().st_size / 1e6)


def load_checkpoint(path: Path, *, fmt: str = "auto", text_encoder_dir: Optional[Path] = None,
                    allow_pickle: bool = False, variant: Optional[str] = None) -> LoadedCheckpoint:
    """Load a VL2E checkpoint strictly and return the model in eval mode.

    fmt: "auto" (detect), "ugotme" (ours) or "reference" (the paper's ``{'model': state_dict}``).
    text_encoder_dir: local Hugging Face folder holding the text encoder's ``config.json``
        (required for the reference format, which does not describe the text encoder).
    allow_pickle: permit arbitrary unpickling (files with a pickled omegaconf config); off by default.
    variant: "reference" or "masked"; None keeps our checkpoint's own variant ("reference" for
        reference files). Both variants share the parameter layout.
    """
    if fmt not in FORMATS:
        raise CheckpointError(f"checkpoint format {fmt!r} not in {FORMATS}")
    if variant is not None and variant not in VARIANTS:
        raise CheckpointError(f"variant {variant!r} not in {VARIANTS}")
    path = Path(path)
    data = _read(path, allow_pickle)
    if not isinstance(data, dict):
        raise CheckpointError(f"{path}: top level is a {type(data).__name__}, expected a dict")
    detected = "ugotme" if data.get("format") == FORMAT else "reference" if "model" in data else None
    if detected is None:
        raise CheckpointError(f"{path}: neither our format (no 'format': {FORMAT!r}) nor the reference "
                              f"format (no 'model' state dict); top-level keys {sorted(map(str, data))[:10]}")
    if fmt != "auto" and fmt != detected:
        raise CheckpointError(f"{path}: asked for format {fmt!r} but the file is in the {detected!r} format")
    state = data.get("model")
    if not isinstance(state, Mapping) or not all(
            isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()):
        raise CheckpointError(f"{path}: 'model' is not a state dict of named tensors")
    info: dict[str, Any] = {"path": str(path), "other_top_level_keys":
                            sorted(str(k) for k in data if k not in ("model", "config", "extra"))}
    if detected == "ugotme":
        config = _our_config(path, data)
        info["extra"] = data.get("extra", {})
    else:
        if text_encoder_dir is None:
            raise CheckpointError(f"{path}: a reference checkpoint does not describe its text encoder; "
                                  "give the local Hugging Face model folder (--text-encoder DIR)")
        config = _reference_config(path, state, Path(text_encoder_dir))
        info["text_encoder_dir"] = str(text_encoder_dir)
    if variant is not None and variant != config.variant:
        log.info("running the checkpoint's weights as variant %r (stored: %r)", variant, config.variant)
        config = config.replace(variant=variant)
    try:
        model = VL2E(config)
    except (ValueError, TypeError, KeyError) as exc:
        raise CheckpointError(f"{path}: cannot build VL2E from its config: {exc}") from exc
    state, dropped = _consume(path, dict(state), model, text_encoder_dir)
    model.load_state_dict(state, strict=True)
    model.eval()
    info["n_parameters"] = sum(p.numel() for p in model.parameters())
    log.info("loaded %s VL2E checkpoint %s (%d tensors, %d dropped, variant %s)", detected, path,
             len(state), len(dropped), config.variant)
    return LoadedCheckpoint(model=model, config=config, fmt=detected, dropped_keys=dropped, info=info)


# --- reading -----------------------------------------------------------------------------------

_CORRUPT = (RuntimeError, EOFError, OSError, KeyError, ValueError, IndexError, TypeError,
            AttributeError, zipfile.BadZipFile)


def _read(path: Path, allow_pickle: bool) -> Any:
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        return _torch_load(path, weights_only=True)
    except pickle.UnpicklingError as exc:
        # Only a well-formed (zip) torch file that holds non-tensor objects earns the opt-in hint.
        if "Weights only load failed" not in str(exc) or not zipfile.is_zipfile(path):
            raise CheckpointError(f"{path}: not a readable checkpoint (corrupt or not a torch file): "
                                  f"{_first_line(exc)}") from exc
        if not allow_pickle:
            raise CheckpointError(
                f"{path}: the file pickles Python objects besides tensors (the reference training code "
                "stores an omegaconf config and the optimizer state); loading them runs arbitrary code. "
                "If you trust this file, opt in with allow_pickle=True (CLI: --trust-pickle). "
                f"Detail: {_first_line(exc)}") from exc
    except _CORRUPT as exc:
        raise CheckpointError(f"{path}: not a readable checkpoint (corrupt or not a torch file): "
                              f"{_first_line(exc)}") from exc
    log.warning("%s: unpickling arbitrary objects because allow_pickle/--trust-pickle was given", path)
    try:
        return _torch_load(path, weights_only=False)
    except (pickle.UnpicklingError, ModuleNotFoundError, *_CORRUPT) as exc:
        raise CheckpointError(f"{path}: unpickling failed: {_first_line(exc)}") from exc


def _torch_load(path: Path, *, weights_only: bool) -> Any:
    # mmap keeps a multi-GB reference file (with optimizer state) out of RAM where possible.
    try:
        return torch.load(path, map_location="cpu", weights_only=weights_only, mmap=True)
    except RuntimeError as exc:
        if "mmap" not in str(exc):
            raise
    return torch.load(path, map_location="cpu", weights_only=weights_only)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


# --- configs -----------------------------------------------------------------------------------

def _our_config(path: Path, data: dict[str, Any]) -> VL2EConfig:
    version = data.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{path}: format_version {version!r} is not supported (this reads "
                              f"{FORMAT_VERSION})")
    raw = data.get("config")
    if not isinstance(raw, dict):
        raise CheckpointError(f"{path}: no 'config' dict")
    try:
        return VL2EConfig.from_dict(raw)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: bad config: {exc}") from exc


def _shape(state: Mapping[str, torch.Tensor], key: str, path: Path) -> tuple[int, ...]:
    if key not in state:
        raise CheckpointError(f"{path}: reference key {key!r} is missing; is this a VL2E checkpoint?")
    return tuple(state[key].shape)


def _count_layers(state: Mapping[str, torch.Tensor], prefix: str) -> int:
    pattern = re.compile(re.escape(prefix) + r"(\d+)\.")
    found = {int(m.group(1)) for k in state if (m := pattern.match(k))}
    return max(found) + 1 if found else 0


def _reference_config(path: Path, state: Mapping[str, torch.Tensor], text_dir: Path) -> VL2EConfig:
    from transformers import AutoConfig

    if not text_dir.is_dir():
        raise CheckpointError(f"text encoder folder {text_dir} does not exist")
    try:
        hf = AutoConfig.from_pretrained(str(text_dir), local_files_only=True)
    except (OSError, ValueError, KeyError) as exc:
        raise CheckpointError(f"text encoder folder {text_dir}: no usable config.json: "
                              f"{_first_line(exc)}") from exc
    hidden, text_in = _shape(state, "text_linear.weight", path)
    if text_in != hf.hidden_size:
        raise CheckpointError(
            f"text encoder folder {text_dir} does not match {path}: its hidden_size is {hf.hidden_size} "
            f"but the checkpoint's text_linear expects {text_in}-d text states")
    vision_ffn = _shape(state, "vision_utt_transformer.layers.0.intermediate.dense.weight", path)[0]
    cross_ffn = _shape(state, "cm_tv_transformer.layers.0.fc1.weight", path)[0]
    if vision_ffn != cross_ffn:
        raise CheckpointError(f"{path}: vision FFN width {vision_ffn} differs from cross-modal FFN "
                              f"width {cross_ffn}; VL2EConfig has one ffn size")
    try:
        return VL2EConfig.for_text_encoder(
            hf,
            variant="reference",
            face_dim=_shape(state, "vision_linear.weight", path)[1],
            hidden=hidden,
            ffn=vision_ffn,
            vision_layers=_count_layers(state, "vision_utt_transformer.layers."),
            cross_layers=_count_layers(state, "cm_tv_transformer.layers."),
            max_frames=_shape(state, "vision_utt_transformer.position_embedding.weight", path)[0],
            num_labels=_shape(state, "classifier.weight", path)[0],
        )
    except ValueError as exc:
        raise CheckpointError(f"{path}: sizes derived from the checkpoint are invalid: {exc}") from exc


# --- strict key matching -----------------------------------------------------------------------

def _name_keys(keys: list[str]) -> str:
    shown = ", ".join(keys[:_SHOW])
    more = f" (+{len(keys) - _SHOW} more)" if len(keys) > _SHOW else ""
    return f"{len(keys)}: {shown}{more}"


def _consume(path: Path, state: dict[str, torch.Tensor], model: VL2E,
             text_dir: Optional[Path]) -> tuple[dict[str, torch.Tensor], list[str]]:
    dropped = sorted(k for k in state if k.startswith(DROPPED_PREFIXES) or k in DROPPED_KEYS)
    for k in dropped:
        del state[k]
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = sorted(k for k in state if k not in expected)
    mismatched = [f"{k} {tuple(state[k].shape)} != model {tuple(v.shape)}"
                  for k, v in expected.items() if k in state and state[k].shape != v.shape]
    if missing or unexpected or mismatched:
        parts = []
        if missing:
            parts.append(f"missing keys {_name_keys(missing)}")
        if unexpected:
            parts.append(f"unexpected keys {_name_keys(unexpected)}")
        if mismatched:
            parts.append(f"shape mismatches {_name_keys(mismatched)}")
        hint = ""
        if text_dir is not None and any(k.startswith("context_encoder.") for k in
                                        missing + unexpected + [m.split(" ")[0] for m in mismatched]):
            hint = f" (the text encoder folder {text_dir} may not match this checkpoint)"
        raise CheckpointError(f"{path} does not match the VL2E model{hint}: " + "; ".join(parts))
    return state, dropped
