"""Builds reference-format VL2E checkpoints with random weights, for tests (not collected by pytest).

The paper's training code saves ``{'opt': omegaconf config, 'model': state_dict, 'optimizer': ...}``
with the keys and shapes of ``shared/reference/vl2e_reference_state_dict.tsv``. Ours has the same key
set and, outside the text encoder, exactly the TSV's shapes; the text encoder is a small RoBERTa
(``SMALL_ROBERTA``) whose ``config.json`` is written into ``text_dir``, so ``text_linear`` takes 64-d
states instead of 1024-d. The unused keys the reference carries (``vision_encoder.logits.*``, the text
``pooler``) are added with their reference shapes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

SMALL_ROBERTA: dict[str, Any] = dict(
    vocab_size=1000, hidden_size=64, num_hidden_layers=2, num_attention_heads=2,
    intermediate_size=128, max_position_embeddings=260, type_vocab_size=1, pad_token_id=1,
    bos_token_id=0, eos_token_id=2, layer_norm_eps=1e-5)
N_WEBFACE_CLASSES = 10575  # size of the unused InceptionResnetV1 logits layer in the reference file
REFERENCE_TSV = Path(__file__).resolve().parents[2] / "shared" / "reference" / "vl2e_reference_state_dict.tsv"


class OptStandIn:
    """Stands in for the pickled omegaconf config of a real reference file (any non-tensor object)."""

    def __init__(self) -> None:
        self.model = {"transformers": {"hidden_size": 768}}
        self.train = {"lr": 4e-7}


def write_small_text_config(text_dir: Path) -> Any:
    """Write the small RoBERTa's config.json into text_dir; return the config."""
    from transformers import RobertaConfig

    cfg = RobertaConfig(**SMALL_ROBERTA)
    Path(text_dir).mkdir(parents=True, exist_ok=True)
    cfg.save_pretrained(str(text_dir))
    return cfg


def randomize_(state: dict[str, torch.Tensor], seed: int = 0, scale: float = 0.05) -> None:
    """Perturb every float tensor in place (non-zero biases), keeping BN variances positive."""
    gen = torch.Generator().manual_seed(seed)
    for key, t in state.items():
        if not t.is_floating_point() or key.endswith(("version", "_float_tensor")):
            continue
        noise = torch.randn(t.shape, generator=gen) * scale
        if key.endswith("running_var"):
            t.copy_(t.abs() + noise.abs() + 0.5)
        else:
            t.add_(noise)


def reference_state_dict(text_dir: Path, seed: int = 0) -> dict[str, torch.Tensor]:
    """A random reference-layout state dict (small text encoder; config.json written to text_dir)."""
    from ugotme.export.models.vl2e import VL2E, VL2EConfig

    hf = write_small_text_config(text_dir)
    torch.manual_seed(seed)
    model = VL2E(VL2EConfig.for_text_encoder(hf, variant="reference"))
    state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    randomize_(state, seed)
    gen = torch.Generator().manual_seed(seed + 1)
    h = hf.hidden_size
    face_dim = model.config.face_dim
    # The reference file's unused tensors, inserted where they sit in its key order.
    out: dict[str, torch.Tensor] = {}
    for key, value in state.items():
        out[key] = value
        if key == f"context_encoder.encoder.layer.{hf.num_hidden_layers - 1}.output.LayerNorm.bias":
            out["context_encoder.pooler.dense.weight"] = torch.randn(h, h, generator=gen) * 0.02
            out["context_encoder.pooler.dense.bias"] = torch.zeros(h)
    out["vision_encoder.logits.weight"] = torch.randn(N_WEBFACE_CLASSES, face_dim, generator=gen) * 0.02
    out["vision_encoder.logits.bias"] = torch.zeros(N_WEBFACE_CLASSES)
    return out


def make_reference_checkpoint(path: Path, text_dir: Path, *, seed: int = 0) -> dict[str, torch.Tensor]:
    """Write ``{'model': state_dict}`` (reference format, loads with weights_only=True) to ``path``
    and return the state dict (``write_training_file`` writes the paper's own way)."""
    state = reference_state_dict(text_dir, seed)
    torch.save({"model": state}, Path(path))
    return state


def add_fitting_tokenizer(text_dir: Path, meld_dir: Path) -> Any:
    """Give ``text_dir`` a tokenizer that fits SMALL_ROBERTA's 1000-entry vocabulary (a MELD BPE of
    900 tokens, pad id 1); returns its TokenizerRecord."""
    import json

    from ugotme.export.graphs.tokenizer import train_meld_bpe

    rec = train_meld_bpe(meld_dir, text_dir, vocab_size=900)
    assert rec.vocab_size <= SMALL_ROBERTA["vocab_size"] and rec.pad_id == 1
    (Path(text_dir) / "tokenizer_config.json").write_text(json.dumps({"tokenizer_class": "RobertaTokenizer"}))
    return rec


def paper_config(neutral_norm: int) -> Any:
    """An omegaconf DictConfig shaped like the paper's conf/config.yaml (needs omegaconf to WRITE)."""
    from omegaconf import OmegaConf

    return OmegaConf.create({
        "cwd": "${hydra:runtime.cwd}", "seed": 1111,
        "data": {"num_labels": 7, "context_max_len": 256, "context_pad_value": 1, "vision_utt_max_len": 100,
                 "transform": {"mean": [0.5, 0.5, 0.5], "std": [0.5, 0.5, 0.5]}},
        "model": {"text_encoder": {"pretrained_path": "princeton-nlp/sup-simcse-roberta-large"},
                  "transformers": {"hidden_size": 768}},
        "train": {"vfeat_neutral_norm": neutral_norm, "vfeat_no_face_ext": 0, "lr": 4e-7,
                  "save_model_path": "${cwd}/saved_model"},
    })


def write_training_file(path: Path, state: dict[str, torch.Tensor], *, neutral_norm: int = 1) -> None:
    """The paper's way: torch.save({'opt': cfg, 'model': state_dict, 'optimizer': optimizer.state_dict()}),
    with a real AdamW state (one step on the classifier's parameters)."""
    params = [torch.nn.Parameter(state["classifier.weight"].clone()),
              torch.nn.Parameter(state["classifier.bias"].clone())]
    opt = torch.optim.AdamW(params, lr=4e-7, weight_decay=0.05)
    sum(p.sum() for p in params).backward()
    opt.step()
    torch.save({"opt": paper_config(neutral_norm), "model": state, "optimizer": opt.state_dict()}, path)


def read_reference_tsv(path: Path = REFERENCE_TSV) -> dict[str, tuple[int, ...]]:
    """key -> shape of the real reference checkpoint (scalars have shape ())."""
    rows = Path(path).read_text(encoding="utf-8").splitlines()[1:]
    out = {}
    for row in rows:
        key, shape, _dtype = row.split("\t")
        out[key] = tuple(int(s) for s in shape.split(",")) if shape else ()
    return out
