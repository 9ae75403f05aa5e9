"""Building blocks of the VL2E fusion head, with the reference checkpoint's parameter names.

Three blocks, each written from the facts of the reference training code (DESIGN.md section 2):

- ``VisionTransformer``: BERT-style post-LN encoder over the face-embedding sequence
  (``position_embedding`` + ``layers.N.transformer_self_attention.selfatt.{query,key,value}``,
  ``...dense_norm.{dense,LayerNorm}``, ``intermediate.dense`` (erf GELU), ``output.{dense,LayerNorm}``),
  TF-style LayerNorm (eps 1e-12 inside the square root), padded keys masked additively with -1e38.
- ``CrossModalTransformer``: MulT/FacialMMT encoder, pre-LN (eps 1e-5), inputs scaled by sqrt(E) plus
  fairseq sinusoidal positions, q/k/v from one ``in_proj_weight``, ``layer_norms[0]`` applied to the
  query and to the key/value input alike, the key/value input not updated between layers, erf GELU
  after ``fc1`` (the reference's FacialMMT-derived module; MulT's original used ReLU), final
  ``layer_norm``. Buffers ``version`` and ``embed_positions._float_tensor`` exist only so the reference
  state dict loads strictly.
- ``AdditiveAttention``: ``score = value(tanh(P(x) + Q(query_vector)))``, padded positions set to
  -inf-like before the softmax, weighted sum over positions.

All tensors here are batch-first: (B, T, E) float32. Nothing writes ``arange`` into a float buffer: the
sinusoidal positions are computed arithmetically so the ONNX graph loads in onnxruntime.
"""

from __future__ import annotations

import math
from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn

# The reference fills padded vision keys with this additive value (its const.ATTN_MASK_FILL).
ATTN_MASK_FILL = -1e38
VISION_LN_EPS = 1e-12
CROSS_LN_EPS = 1e-5
# Finite stand-in for -inf where a mask replaces scores (no NaN when every position is masked).
_NEG = torch.finfo(torch.float32).min


class TFLayerNorm(nn.Module):
    """LayerNorm in the TF style (epsilon inside the square root), parameters ``weight``/``bias``."""

    def __init__(self, hidden: int, eps: float = VISION_LN_EPS) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(hidden))
        self.bias = nn.Parameter(torch.zeros(hidden))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        u = x.mean(-1, keepdim=True)
        s = (x - u).pow(2).mean(-1, keepdim=True)
        return self.weight * ((x - u) / torch.sqrt(s + self.eps)) + self.bias


# --- vision path: post-LN BERT-style encoder --------------------------------------------------

class _SelfAttention(nn.Module):
    def __init__(self, hidden: int, heads: int, dropout: float) -> None:
        super().__init__()
        if hidden % heads:
            raise ValueError(f"hidden size {hidden} is not a multiple of {heads} heads")
        self.heads = heads
        self.head_dim = hidden // heads
        self.query = nn.Linear(hidden, hidden)
        self.key = nn.Linear(hidden, hidden)
        self.value = nn.Linear(hidden, hidden)
        self.dropout = nn.Dropout(dropout)

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        b, t, _ = x.shape
        return x.view(b, t, self.heads, self.head_dim).permute(0, 2, 1, 3)

    def forward(self, x: torch.Tensor, additive_mask: torch.Tensor) -> torch.Tensor:
        q, k, v = self._split(self.query(x)), self._split(self.key(x)), self._split(self.value(x))
        scores = torch.matmul(q, k.transpose(-1, -2)) / math.sqrt(self.head_dim) + additive_mask
        probs = self.dropout(torch.softmax(scores, dim=-1))
        out = torch.matmul(probs, v).permute(0, 2, 1, 3)
        return out.reshape(out.shape[0], out.shape[1], -1)


class _ResidualNorm(nn.Module):
    """dense -> dropout -> LayerNorm(x + residual)."""

    def __init__(self, in_dim: int, hidden: int, dropout: float) -> None:
        super().__init__()
        self.dense = nn.Linear(in_dim, hidden)
        self.LayerNorm = TFLayerNorm(hidden, VISION_LN_EPS)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, residual: torch.Tensor) -> torch.Tensor:
        return self.LayerNorm(self.dropout(self.dense(x)) + residual)


class _MultiHeadSelfAttention(nn.Module):
    def __init__(self, hidden: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.selfatt = _SelfAttention(hidden, heads, dropout)
        self.dense_norm = _ResidualNorm(hidden, hidden, dropout)

    def forward(self, x: torch.Tensor, additive_mask: torch.Tensor) -> torch.Tensor:
        return self.dense_norm(self.selfatt(x, additive_mask), x)


class _Intermediate(nn.Module):
    def __init__(self, hidden: int, ffn: int) -> None:
        super().__init__()
        self.dense = nn.Linear(hidden, ffn)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.gelu(self.dense(x))  # erf GELU, as the reference's gelu()


class _VisionLayer(nn.Module):
    def __init__(self, hidden: int, heads: int, ffn: int, dropout: float) -> None:
        super().__init__()
        self.transformer_self_attention = _MultiHeadSelfAttention(hidden, heads, dropout)
        self.intermediate = _Intermediate(hidden, ffn)
        self.output = _ResidualNorm(ffn, hidden, dropout)

    def forward(self, x: torch.Tensor, additive_mask: torch.Tensor) -> torch.Tensor:
        attn = self.transformer_self_attention(x, additive_mask)
        return self.output(self.intermediate(attn), attn)


class VisionTransformer(nn.Module):
    """Learned positions + post-LN self-attention layers over the projected face sequence."""

    def __init__(self, hidden: int, heads: int, ffn: int, layers: int, max_frames: int,
                 dropout: float) -> None:
        super().__init__()
        self.position_embedding = nn.Embedding(max_frames, hidden)
        self.layers = nn.ModuleList(_VisionLayer(hidden, heads, ffn, dropout) for _ in range(layers))

    def forward(self, x: torch.Tensor, additive_mask: torch.Tensor) -> torch.Tensor:
        """x (B, F, E) float32 with F <= max_frames; additive_mask (B, 1, 1, F) float32 (0 or -1e38)
        -> (B, F, E) float32."""
        # Slice instead of arange: positions 0..F-1 (exports as a Slice on the weight).
        x = x + self.position_embedding.weight[: x.shape[1]].unsqueeze(0)
        for layer in self.layers:
            x = layer(x, additive_mask)
        return x


def vision_additive_mask(mask: torch.Tensor) -> torch.Tensor:
    """(B, F) int64 0/1 -> (B, 1, 1, F) float32: 0 for real frames, -1e38 for padded ones."""
    return (1.0 - mask.to(torch.float32))[:, None, None, :] * ATTN_MASK_FILL


# --- cross-modal path: MulT-style pre-LN encoder ----------------------------------------------

class SinusoidalPositions(nn.Module):
    """fairseq sinusoidal positions with padding_idx 0, computed without a lookup table.

    The reference numbers the positions of a (B, T) "token" tensor, which it takes from the first
    feature channel of the input: entries equal to 0 count as padding and get the all-zero embedding
    of position 0, all others get position t + 1 (right padding, no left pad). Embedding of position
    p: ``cat(sin(p * f), cos(p * f))`` with ``f_i = exp(-i * ln(10000) / (E/2 - 1))``.
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim
        half = dim // 2
        scale = math.log(10000) / (half - 1)
        # Not persistent: the reference state dict holds only the dummy ``_float_tensor``.
        self.register_buffer("inv_freq", torch.exp(torch.arange(half, dtype=torch.float32) * -scale),
                             persistent=False)
        self.register_buffer("_float_tensor", torch.zeros(1))

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens (B, T) float32 (first channel of the input) -> (B, T, E) float32."""
        ones = torch.ones_like(tokens)
        positions = torch.cumsum(ones, dim=1)  # 1..T as float32, exact integers
        angles = positions.unsqueeze(-1) * self.inv_freq
        emb = torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)
        if self.dim % 2:
            emb = F.pad(emb, (0, 1))
        keep = (tokens != 0).to(emb.dtype).unsqueeze(-1)
        return emb * keep


class _CrossAttention(nn.Module):
    """fairseq MultiheadAttention: q/k/v from one ``in_proj_weight`` (3E, E), ``out_proj``."""

    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"hidden size {dim} is not a multiple of {heads} heads")
        self.dim = dim
        self.heads = heads
        self.head_dim = dim // heads
        self.scaling = self.head_dim ** -0.5
        self.in_proj_weight = nn.Parameter(torch.empty(3 * dim, dim))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * dim))
        self.out_proj = nn.Linear(dim, dim)
        self.dropout = dropout
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.xavier_uniform_(self.out_proj.weight)
        nn.init.zeros_(self.out_proj.bias)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        b, t, _ = x.shape
        return x.view(b, t, self.heads, self.head_dim).transpose(1, 2)

    def forward(self, query: torch.Tensor, kv: torch.Tensor,
                key_mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        """query (B, Tq, E), kv (B, Tk, E) float32; key_mask (B, Tk) 0/1 or None -> (B, Tq, E)."""
        e = self.dim
        w, b = self.in_proj_weight, self.in_proj_bias
        q = F.linear(query, w[:e], b[:e]) * self.scaling
        k = F.linear(kv, w[e:2 * e], b[e:2 * e])
        v = F.linear(kv, w[2 * e:], b[2 * e:])
        q, k, v = self._heads(q), self._heads(k), self._heads(v)
        scores = torch.matmul(q, k.transpose(-1, -2))
        if key_mask is not None:
            valid = (key_mask > 0)[:, None, None, :]
            scores = scores.masked_fill(~valid, _NEG)
        probs = torch.softmax(scores, dim=-1)
        if key_mask is not None:
            # With no valid key at all the row attends to nothing (zeros), not to the padding.
            probs = probs * valid.to(probs.dtype)
        probs = F.dropout(probs, p=self.dropout, training=self.training)
        out = torch.matmul(probs, v).transpose(1, 2)
        return self.out_proj(out.reshape(out.shape[0], out.shape[1], e))


class _CrossLayer(nn.Module):
    def __init__(self, dim: int, heads: int, ffn: int, dropout: float, activation: str) -> None:
        super().__init__()
        self.self_attn = _CrossAttention(dim, heads, dropout)
        self.fc1 = nn.Linear(dim, ffn)
        self.fc2 = nn.Linear(ffn, dim)
        self.layer_norms = nn.ModuleList(nn.LayerNorm(dim, eps=CROSS_LN_EPS) for _ in range(2))
        self.dropout = dropout
        if activation not in ("gelu", "relu"):
            raise ValueError(f"cross-modal activation {activation!r} not in ('gelu', 'relu')")
        self.activation = activation
        for fc in (self.fc1, self.fc2):
            nn.init.xavier_uniform_(fc.weight)
            nn.init.zeros_(fc.bias)

    def forward(self, x: torch.Tensor, kv: torch.Tensor,
                key_mask: Optional[torch.Tensor]) -> torch.Tensor:
        residual = x
        kv = self.layer_norms[0](kv)  # the same norm for query and key/value (k and v are one input)
        x = self.self_attn(self.layer_norms[0](x), kv, key_mask)
        x = residual + F.dropout(x, p=self.dropout, training=self.training)
        residual = x
        h = self.fc1(self.layer_norms[1](x))
        h = F.gelu(h) if self.activation == "gelu" else F.relu(h)
        h = self.fc2(F.dropout(h, p=self.dropout, training=self.training))
        return residual + F.dropout(h, p=self.dropout, training=self.training)


class CrossModalTransformer(nn.Module):
    """One module, used for both directions (text->vision and vision->text) by the reference."""

    def __init__(self, dim: int, heads: int, ffn: int, layers: int, dropout: float,
                 activation: str = "gelu") -> None:
        super().__init__()
        self.embed_scale = math.sqrt(dim)
        self.embed_positions = SinusoidalPositions(dim)
        self.layers = nn.ModuleList(_CrossLayer(dim, heads, ffn, dropout, activation)
                                    for _ in range(layers))
        self.register_buffer("version", torch.tensor([2.0]))
        self.layer_norm = nn.LayerNorm(dim, eps=CROSS_LN_EPS)

    def _embed(self, x: torch.Tensor) -> torch.Tensor:
        return self.embed_scale * x + self.embed_positions(x[:, :, 0])

    def forward(self, x_q: torch.Tensor, x_kv: torch.Tensor,
                key_mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        """x_q (B, Tq, E), x_kv (B, Tk, E) float32; key_mask (B, Tk) int64 0/1 for the masked
        variant, None for the reference (no key-padding mask) -> (B, Tq, E) float32."""
        x = self._embed(x_q)
        kv = self._embed(x_kv)  # not updated between layers (MulT)
        for layer in self.layers:
            x = layer(x, kv, key_mask)
        return self.layer_norm(x)


# --- pooling --------------------------------------------------------------------------------

class AdditiveAttention(nn.Module):
    """Masked additive-attention pooling with a learned query vector (FacialMMT form)."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.query_vector = nn.Parameter(torch.randn(dim))
        self.value = nn.Linear(hidden, 1)
        self.P = nn.Linear(dim, hidden)
        self.Q = nn.Linear(dim, hidden)
        self.tanh = nn.Tanh()

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """x (B, L, E) float32, mask (B, L) 0/1 -> pooled (B, E) float32."""
        scores = self.value(self.tanh(self.P(x) + self.Q(self.query_vector))).squeeze(-1)
        scores = scores.masked_fill(mask == 0, _NEG)  # exp underflows to 0, as -inf would
        alpha = torch.softmax(scores, dim=-1)
        return torch.bmm(alpha.unsqueeze(1), x).squeeze(1)
