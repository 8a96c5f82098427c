"""A small LLaMA-style causal decoder (RMSNorm, rotary position embeddings, SwiGLU) with a KV cache.

One readable file in the spirit of nanoGPT's ``model.py``. What it adds to the textbook decoder:

- **Explicit positions.** ``forward`` takes per-token position ids ``(B, T)``. Rotary embeddings only see
  *relative* offsets, so a batch whose sequences have padding in the middle (e.g. prompts of different
  lengths followed by a query) gives, at every real token, exactly what the unpadded sequence would.
- **Padding mask.** ``valid (B, T)`` marks real tokens; padded keys are never attended to. (A padded query
  row attends to itself only, so nothing becomes NaN; its output is meaningless and must be ignored.)
- **KV cache.** Pass a :class:`KVCache` to ``forward`` and only the new tokens are computed; their keys and
  values are appended. Incremental decoding equals full recomputation (tested to 1e-5).

Attention is plain causal in token order (ICRT: no block structure between prompt and query).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

__all__ = ["DecoderConfig", "CausalDecoder", "KVCache", "SequenceTooLongError"]


class SequenceTooLongError(ValueError):
    """A sequence (or a cache plus new tokens) is longer than ``max_seq_len``."""


@dataclass
class DecoderConfig:
    d_model: int = 256
    n_layers: int = 4
    n_heads: int = 4
    # SwiGLU hidden width; None -> LLaMA's 8/3 * d_model rounded up to a multiple of 64.
    ffn_hidden: int | None = None
    dropout: float = 0.1
    # Longest token sequence (positions 0..max_seq_len-1) the model is built for.
    max_seq_len: int = 512
    rope_theta: float = 10000.0
    norm_eps: float = 1e-6

    def __post_init__(self) -> None:
        if self.d_model % self.n_heads != 0:
            raise ValueError(f"d_model={self.d_model} must be divisible by n_heads={self.n_heads}")
        if (self.d_model // self.n_heads) % 2 != 0:
            raise ValueError(f"head size d_model/n_heads={self.d_model // self.n_heads} must be even for RoPE")
        if self.ffn_hidden is None:
            self.ffn_hidden = 64 * math.ceil(8 * self.d_model / 3 / 64)


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        x32 = x.float()
        return (x32 * torch.rsqrt(x32.pow(2).mean(-1, keepdim=True) + self.eps)).type_as(x) * self.weight


def rope_tables(head_dim: int, max_len: int, theta: float) -> tuple[Tensor, Tensor]:
    """cos/sin tables ``(max_len, head_dim // 2)`` for rotary embeddings."""
    inv_freq = 1.0 / (theta ** (torch.arange(0, head_dim, 2, dtype=torch.float32) / head_dim))
    freqs = torch.outer(torch.arange(max_len, dtype=torch.float32), inv_freq)
    return freqs.cos(), freqs.sin()


def apply_rope(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotate pairs (x[..., 2i], x[..., 2i+1]) of ``x (B, H, T, Dh)`` by per-token angles ``(B, 1, T, Dh/2)``."""
    x1, x2 = x.float()[..., 0::2], x.float()[..., 1::2]
    out = torch.stack((x1 * cos - x2 * sin, x1 * sin + x2 * cos), dim=-1).flatten(-2)
    return out.type_as(x)


class KVCache:
    """Per-layer keys/values ``(B, H, T, Dh)`` plus the validity mask ``(B, T)`` of the cached tokens."""

    def __init__(self, n_layers: int):
        self.k: list[Tensor | None] = [None] * n_layers
        self.v: list[Tensor | None] = [None] * n_layers
        self.valid: Tensor | None = None

    @property
    def length(self) -> int:
        return 0 if self.valid is None else self.valid.shape[1]

    def append(self, layer: int, k: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
        if self.k[layer] is not None:
            k = torch.cat([self.k[layer], k], dim=2)
            v = torch.cat([self.v[layer], v], dim=2)
        self.k[layer], self.v[layer] = k, v
        return k, v

    def keep(self, index: Tensor) -> None:
        """Keep only the cached tokens at ``index`` (1-D, token axis) in every layer."""
        for i in range(len(self.k)):
            if self.k[i] is not None:
                self.k[i] = self.k[i].index_select(2, index)
                self.v[i] = self.v[i].index_select(2, index)
        if self.valid is not None:
            self.valid = self.valid.index_select(1, index)


class Attention(nn.Module):
    def __init__(self, cfg: DecoderConfig):
        super().__init__()
        self.n_heads, self.head_dim = cfg.n_heads, cfg.d_model // cfg.n_heads
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model, bias=False)
        self.proj = nn.Linear(cfg.d_model, cfg.d_model, bias=False)
        self.dropout = cfg.dropout
        self.resid_drop = nn.Dropout(cfg.dropout)

    def forward(self, x: Tensor, cos: Tensor, sin: Tensor, mask: Tensor, cache: KVCache | None,
                layer: int) -> Tensor:
        B, T, C = x.shape
        q, k, v = self.qkv(x).view(B, T, 3, self.n_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
        if cache is not None:
            k, v = cache.append(layer, k, v)
        y = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0
        )
        return self.resid_drop(self.proj(y.transpose(1, 2).reshape(B, T, C)))


class SwiGLU(nn.Module):
    def __init__(self, cfg: DecoderConfig):
        super().__init__()
        self.w_gate = nn.Linear(cfg.d_model, cfg.ffn_hidden, bias=False)
        self.w_up = nn.Linear(cfg.d_model, cfg.ffn_hidden, bias=False)
        self.w_down = nn.Linear(cfg.ffn_hidden, cfg.d_model, bias=False)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x: Tensor) -> Tensor:
        return self.drop(self.w_down(F.silu(self.w_gate(x)) * self.w_up(x)))


class Block(nn.Module):
    def __init__(self, cfg: DecoderConfig):
        super().__init__()
        self.attn_norm = RMSNorm(cfg.d_model, cfg.norm_eps)
        self.attn = Attention(cfg)
        self.ffn_norm = RMSNorm(cfg.d_model, cfg.norm_eps)
        self.ffn = SwiGLU(cfg)

    def forward(self, x: Tensor, cos: Tensor, sin: Tensor, mask: Tensor, cache: KVCache | None,
                layer: int) -> Tensor:
        x = x + self.attn(self.attn_norm(x), cos, sin, mask, cache, layer)
        return x + self.ffn(self.ffn_norm(x))


class CausalDecoder(nn.Module):
    """Stack of pre-norm blocks over input embeddings ``(B, T, d_model)``; returns normed hidden states."""

    def __init__(self, cfg: DecoderConfig):
        super().__init__()
        self.cfg = cfg
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layers))
        self.norm = RMSNorm(cfg.d_model, cfg.norm_eps)
        cos, sin = rope_tables(cfg.d_model // cfg.n_heads, cfg.max_seq_len, cfg.rope_theta)
        # Not saved: rebuilt from the config, so checkpoints do not depend on the table size.
        self.register_buffer("rope_cos", cos, persistent=False)
        self.register_buffer("rope_sin", sin, persistent=False)
        self.apply(self._init_weights)
        # GPT-2/nanoGPT: scale the residual output projections by 1/sqrt(2 * n_layers).
        for name, p in self.named_parameters():
            if name.endswith("proj.weight") or name.endswith("w_down.weight"):
                nn.init.normal_(p, mean=0.0, std=0.02 / math.sqrt(2 * cfg.n_layers))

    @staticmethod
    def _init_weights(m: nn.Module) -> None:
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, mean=0.0, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)

    def new_cache(self) -> KVCache:
        return KVCache(self.cfg.n_layers)

    def forward(self, x: Tensor, positions: Tensor | None = None, valid: Tensor | None = None,
                cache: KVCache | None = None) -> Tensor:
        """Run the decoder.

        Args:
            x: token embeddings ``(B, T, d_model)`` (the *new* tokens when a cache is given).
            positions: position ids ``(B, T)`` (long). Default: ``cache.length + arange(T)``.
            valid: ``(B, T)`` bool, False for padding tokens. Default: all valid.
            cache: a :class:`KVCache` to read and extend (incremental decoding), or None.

        Raises:
            SequenceTooLongError: a position id is ``>= max_seq_len``.
        """
        B, T, _ = x.shape
        past = cache.length if cache is not None else 0
        if positions is None:
            positions = torch.arange(past, past + T, device=x.device).expand(B, T)
        if valid is None:
            valid = torch.ones(B, T, dtype=torch.bool, device=x.device)
        if T > 0 and int(positions.max()) >= self.cfg.max_seq_len:
            raise SequenceTooLongError(
                f"token position {int(positions.max())} does not fit max_seq_len={self.cfg.max_seq_len}; "
                "raise the decoder's max_seq_len (policy: --policy.max_seq_len) or shorten the sequence"
            )
        if int(positions.min()) < 0:
            raise ValueError("position ids must be >= 0")
        cos = self.rope_cos[positions].unsqueeze(1)  # (B, 1, T, Dh/2)
        sin = self.rope_sin[positions].unsqueeze(1)

        # Mask (B, 1, T, past+T): key valid AND key index <= query index (token order); self always allowed.
        all_valid = valid if cache is None or cache.valid is None else torch.cat([cache.valid, valid], dim=1)
        q_idx = torch.arange(past, past + T, device=x.device)[:, None]
        k_idx = torch.arange(past + T, device=x.device)[None, :]
        mask = (k_idx <= q_idx)[None] & all_valid[:, None, :]
        mask = (mask | (k_idx == q_idx)[None]).unsqueeze(1)
        if cache is not None:
            cache.valid = all_valid

        h = self.drop(x)
        for i, block in enumerate(self.blocks):
            h = block(h, cos, sin, mask, cache, i)
        return self.norm(h)
