"""VL2E checkpoints: our self-describing format, and the paper's reference format, loaded strictly.

Our format (``save_checkpoint``) is a plain dict that ``torch.load(path, weights_only=True)`` reads::

    {"format": "ugotme-vl2e", "format_version": 1, "config": asdict(VL2EConfig),
     "model": state_dict, "extra": plain data}

The reference format has the keys and shapes of ``shared/reference/vl2e_reference_state_dict.tsv``
in one of three forms (``REFERENCE_FORMS``): the paper's training file ``{'opt': omegaconf config,
'model': state_dict, 'optimizer': ...}``, the wrapper ``{'model': state_dict}``, or the bare state
dict (recognised by its keys). Files are read with ``weights_only=True`` where they allow it, else
with the restricted unpickler of ``safe_pickle``: foreign classes under ``opt``/``optimizer`` become
inert stand-ins (omegaconf need not be installed; the config's plain values are kept in
``LoadedCheckpoint.options``), a foreign class anywhere else is refused, naming it. Only
``allow_pickle=True`` (CLI ``--trust-pickle``) unpickles such a file in full. The optimizer state is
dropped unread (the file is memory-mapped). The text encoder's Hugging Face config comes from the
user's local model folder; every other size is derived from tensor shapes. Loading is strict: every
key is consumed (the unused ``vision_encoder.logits.*`` and ``context_encoder.pooler.*`` are dropped
and listed), none is missing.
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

from ugotme.export.models.safe_pickle import plain_values, restricted_load, stand_ins
from ugotme.export.models.vl2e import VARIANTS, VL2E, VL2EConfig

log = logging.getLogger(__name__)

FORMAT = "ugotme-vl2e"
FORMAT_VERSION = 1
FORMATS: tuple[str, ...] = ("auto", "ugotme", "reference")

# Reference keys that VL2E does not use: accepted and dropped (listed in dropped_keys).
DROPPED_PREFIXES: tuple[str, ...] = ("vision_encoder.logits.", "context_encoder.pooler.")
# Older transformers versions saved this buffer; it carries no weights.
DROPPED_KEYS: tuple[str, ...] = ("context_encoder.embeddings.position_ids",)
_SHOW = 10  # bad keys named in an error message
# Top-level parts of a reference training file whose foreign classes may stay inert stand-ins.
IGNORED_PARTS: tuple[str, ...] = ("opt", "optimizer")
# A bare state dict is taken for a reference one when it holds these keys.
REFERENCE_ANCHOR_KEYS: tuple[str, ...] = ("text_linear.weight", "vision_linear.weight", "classifier.weight",
                                          "additive_attn.query_vector")
REFERENCE_FORMS: tuple[str, ...] = ("training file", "model wrapper", "bare state dict")


class CheckpointError(UGotMeError, ValueError):
    """A checkpoint is missing, unreadable, or does not match the model (the message says how)."""


@dataclass
class LoadedCheckpoint:
    model: VL2E  # in eval mode
    config: VL2EConfig
    fmt: str  # "ugotme" | "reference"
    dropped_keys: list[str] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)
    form: str = ""  # reference files: one of REFERENCE_FORMS
    options: dict[str, Any] = field(default_factory=dict)  # the plain values of a reference file's 'opt'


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

    fmt: "auto" (detect), "ugotme" (ours) or "reference" (the paper's, any of ``REFERENCE_FORMS``).
    text_encoder_dir: local Hugging Face folder holding the text encoder's ``config.json``
        (required for the reference format, which does not describe the text encoder).
    allow_pickle: unpickle in full a file whose foreign objects lie outside ``opt``/``optimizer``
        (it can run code); off by default. The paper's training files never need it.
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
    # memory-mapped: dropping the optimizer state never reads its tensors
    had_optimizer = data.pop("optimizer", None) is not None
    detected, form, state = _detect(path, data, had_optimizer)
    if fmt != "auto" and fmt != detected:
        raise CheckpointError(f"{path}: asked for format {fmt!r} but the file is in the {detected!r} format")
    if not isinstance(state, Mapping) or not all(
            isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()):
        raise CheckpointError(f"{path}: 'model' is not a state dict of named tensors")
    others = [] if form == "bare state dict" else [str(k) for k in data if k not in ("model", "config", "extra")]
    info: dict[str, Any] = {"path": str(path), "other_top_level_keys":
                            sorted(others + (["optimizer"] if had_optimizer else []))}
    options: dict[str, Any] = {}
    if detected == "ugotme":
        config = _our_config(path, data)
        info["extra"] = data.get("extra", {})
    else:
        if text_encoder_dir is None:
            raise CheckpointError(f"{path}: a reference checkpoint does not describe its text encoder; "
                                  "give the local Hugging Face model folder (--text-encoder DIR)")
        config = _reference_config(path, state, Path(text_encoder_dir))
        info["text_encoder_dir"] = str(text_encoder_dir)
        options = _reference_options(data) if form == "training file" else {}
        log.info("%s: reference format, %s%s", path, form,
                 "; optimizer state skipped unread" if had_optimizer else "")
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
    return LoadedCheckpoint(model=model, config=config, fmt=detected, dropped_keys=dropped, info=info,
                            form=form, options=options)


def _detect(path: Path, data: dict[Any, Any], had_optimizer: bool) -> tuple[str, str, Any]:
    """(format, reference form or "", the state dict) of a loaded file."""
    if data.get("format") == FORMAT:
        return "ugotme", "", data.get("model")
    if "model" in data:
        form = "training file" if "opt" in data or had_optimizer else "model wrapper"
        return "reference", form, data["model"]
    if all(k in data for k in REFERENCE_ANCHOR_KEYS) and all(isinstance(k, str) for k in data):
        return "reference", "bare state dict", data
    raise CheckpointError(
        f"{path}: neither our format (no 'format': {FORMAT!r}) nor the reference format (no 'model' state "
        f"dict, and not a bare state dict with the reference keys {list(REFERENCE_ANCHOR_KEYS)}); top-level "
        f"keys {sorted(map(str, data))[:10]}")


def _reference_options(data: dict[Any, Any]) -> dict[str, Any]:
    """The plain values of a training file's ``opt`` (an omegaconf config read through stand-ins,
    or a plain dict); {} when it holds none."""
    values = plain_values(data.get("opt"))
    return values if isinstance(values, dict) else {}


# --- reading -----------------------------------------------------------------------------------

_CORRUPT = (RuntimeError, EOFError, OSError, KeyError, ValueError, IndexError, TypeError,
            AttributeError, zipfile.BadZipFile)


def _read(path: Path, allow_pickle: bool) -> Any:
    """The file's top-level object, memory-mapped where possible (see the module docstring)."""
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        data = _torch_load(path, weights_only=True)
    except pickle.UnpicklingError as exc:
        # Only a well-formed (zip) torch file that holds non-tensor objects goes on to the restricted reader.
        if "Weights only load failed" not in str(exc) or not zipfile.is_zipfile(path):
            raise _unreadable(path, exc) from exc
        data = _read_restricted(path, allow_pickle)
    except _CORRUPT as exc:
        raise _unreadable(path, exc) from exc
    return data


def _read_restricted(path: Path, allow_pickle: bool) -> Any:
    """Foreign classes under ``IGNORED_PARTS`` become stand-ins; anywhere else they are refused
    (or, with ``allow_pickle``, the file is unpickled in full)."""
    try:
        data = restricted_load(path)
    except (pickle.UnpicklingError, *_CORRUPT) as exc:
        raise _unreadable(path, exc) from exc
    kept = {k: v for k, v in data.items() if k not in IGNORED_PARTS} if isinstance(data, dict) else data
    refused = sorted({f"{p.origin} (at {p.path or 'top level'})" for p in stand_ins(kept)})
    if not refused:
        ignored = sorted({p.origin for p in stand_ins(data)})
        if ignored:
            log.info("%s: read without unpickling %d foreign classes under %s (inert stand-ins, never "
                     "called): %s", path, len(ignored), "/".join(IGNORED_PARTS), ", ".join(ignored[:_SHOW]))
        return data
    if not allow_pickle:
        raise CheckpointError(
            f"{path}: the file pickles Python objects outside {'/'.join(IGNORED_PARTS)}: "
            f"{', '.join(refused[:_SHOW])}; only tensors and plain containers are read there. Unpickling "
            "them runs arbitrary code: if you trust this file, opt in with allow_pickle=True "
            "(CLI: --trust-pickle).")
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


def _unreadable(path: Path, exc: BaseException) -> CheckpointError:
    return CheckpointError(f"{path}: not a readable checkpoint (corrupt or not a torch file): {_first_line(exc)}")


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
    _check_text_folder(path, state, text_dir, hf)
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


def _check_text_folder(path: Path, state: Mapping[str, torch.Tensor], text_dir: Path, hf: Any) -> None:
    """The folder's layer count and vocabulary must be the checkpoint's text encoder's."""
    layers = _count_layers(state, "context_encoder.encoder.layer.")
    emb = state.get("context_encoder.embeddings.word_embeddings.weight")
    vocab = int(emb.shape[0]) if emb is not None else None
    folder_layers = getattr(hf, "num_hidden_layers", None)
    folder_vocab = getattr(hf, "vocab_size", None)
    found = []
    if layers and folder_layers is not None and layers != folder_layers:
        found.append(f"{folder_layers} layers in the folder, {layers} in the checkpoint")
    if vocab is not None and folder_vocab is not None and vocab != folder_vocab:
        found.append(f"a vocabulary of {folder_vocab} tokens in the folder, {vocab} in the checkpoint")
    if found:
        raise CheckpointError(f"text encoder folder {text_dir} does not match {path}: " + "; ".join(found))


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
