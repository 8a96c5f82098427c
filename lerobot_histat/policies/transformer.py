"""A small LLaMA-style causal decoder (RMSNorm, rotary position embeddings, SwiGLU) with a KV cache.

One readable file in the spirit of nanoGPT's ``model.py``. What it adds to the textbook decoder:

- **Explicit positions.** ``forward`` takes per-token position ids ``(B, T)``. Rotary embeddings only see
  *relative* offsets, so a batch whose sequences have padding in the middle (e.g. prompts of different
  lengths followed by a query) gives, at every real token, exactly what the unpadded sequence would.
- **Padding mask.** ``valid (B, T)`` marks real tokens; padded keys are never attended to. (A padded query
  row attends to itself only, so nothing becomes NaN; its output is meaningless and must be ignored.)
- **KV cache and shared prefixes.** Pass a :class:`KVCache` and only the new tokens are computed; their
  keys/values are appended. A cache filled by one pass over G prefix sequences can be gathered into B
  rows (:meth:`KVCache.gather`) and extended by a pass over B continuations: a prompt shared by several
  query windows is computed once (training), and a rollout appends one step at a time (inference).
  Incremental decoding equals full recomputation (tested to 1e-5).
- **Fused attention where the mask allows.** No cache and no padding -> ``is_causal=True``; one new token
  that may see every cached one -> no mask at all; PyTorch then picks its fused kernels. Other cases build
  a boolean mask.

:class:`RolloutContext` keeps the context of a rollout: the prompt, encoded once, then a sliding window of
at most ``window_steps`` query steps, so that inference never shows the model a longer query history than
training windows do.

Attention is plain causal in token order (ICRT: no block structure between prompt and query).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

__all__ = ["DecoderConfig", "CausalDecoder", "KVCache", "RolloutContext", "SequenceTooLongError"]


class SequenceTooLongError(ValueError):
    """A sequence (or a cache plus new tokens) is longer than ``max_seq_len``."""


@dataclass
class DecoderConfig:
    d_model: int = 256
    n_layers: int = 4
    n_heads: int = 4
    # SwiGLU hidden width; None -> LLaMA's 8/3 * d_model rounded up to a multiple of 64.
    ffn_hidden: int | None = None
    dropout: float = 0.0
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
        return F.rms_norm(x, (x.shape[-1],), self.weight, self.eps)


def rope_tables(head_dim: int, max_len: int, theta: float) -> tuple[Tensor, Tensor]:
    """cos/sin tables ``(max_len, head_dim // 2)`` for rotary embeddings."""
    inv_freq = 1.0 / (theta ** (torch.arange(0, head_dim, 2, dtype=torch.float32) / head_dim))
    freqs = torch.outer(torch.arange(max_len, dtype=torch.float32), inv_freq)
    return freqs.cos(), freqs.sin()


def apply_rope(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotate the halves (x[..., :Dh/2], x[..., Dh/2:]) of ``x (..., T, Dh)`` by per-token angles
    ``cos/sin (..., T, Dh/2)`` (the "rotate half" layout: one concat, no interleaving copies)."""
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat((x1 * cos - x2 * sin, x1 * sin + x2 * cos), dim=-1)


class KVCache:
    """Per-layer keys/values ``(B, H, T, Dh)`` plus the validity mask ``(B, T)`` of the cached tokens.

    ``capacity=None`` grows by concatenation (differentiable: training shares a prompt's cache this way).
    With a ``capacity`` (inference), keys/values are written in place into buffers of that many tokens, so a
    rollout step copies only its new tokens instead of the whole cache.
    """

    def __init__(self, n_layers: int, capacity: int | None = None):
        self.k: list[Tensor | None] = [None] * n_layers
        self.v: list[Tensor | None] = [None] * n_layers
        self.valid: Tensor | None = None
        self.capacity = capacity
        self._k_buf: list[Tensor | None] = [None] * n_layers
        self._v_buf: list[Tensor | None] = [None] * n_layers

    @property
    def length(self) -> int:
        return 0 if self.valid is None else self.valid.shape[1]

    def append(self, layer: int, k: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
        if self.capacity is None:
            if self.k[layer] is not None:
                k = torch.cat([self.k[layer], k], dim=2)
                v = torch.cat([self.v[layer], v], dim=2)
            self.k[layer], self.v[layer] = k, v
            return k, v
        n = 0 if self.k[layer] is None else self.k[layer].shape[2]
        if self._k_buf[layer] is None:
            B, H, _, D = k.shape
            self._k_buf[layer] = k.new_empty(B, H, self.capacity, D)
            self._v_buf[layer] = v.new_empty(B, H, self.capacity, D)
        if n + k.shape[2] > self.capacity:
            raise SequenceTooLongError(f"the KV cache holds {self.capacity} tokens; {n} + {k.shape[2]} do not fit")
        self._k_buf[layer][:, :, n: n + k.shape[2]] = k
        self._v_buf[layer][:, :, n: n + v.shape[2]] = v
        self.k[layer] = self._k_buf[layer][:, :, : n + k.shape[2]]
        self.v[layer] = self._v_buf[layer][:, :, : n + v.shape[2]]
        return self.k[layer], self.v[layer]

    def keep(self, index: Tensor) -> None:
        """Keep only the cached tokens at ``index`` (1-D, token axis) in every layer."""
        for i in range(len(self.k)):
            if self.k[i] is not None:
                k, v = self.k[i].index_select(2, index), self.v[i].index_select(2, index)
                if self.capacity is None:
                    self.k[i], self.v[i] = k, v
                else:
                    self.k[i] = self.v[i] = None
                    self.append(i, k, v)
        if self.valid is not None:
            self.valid = self.valid.index_select(1, index)

    def gather(self, index: Tensor) -> KVCache:
        """A new cache whose row ``b`` is row ``index[b]`` of this one (batch axis; differentiable)."""
        out = KVCache(len(self.k))
        out.k = [None if k is None else k.index_select(0, index) for k in self.k]
        out.v = [None if v is None else v.index_select(0, index) for v in self.v]
        out.valid = None if self.valid is None else self.valid.index_select(0, index)
        return out


class Attention(nn.Module):
    def __init__(self, cfg: DecoderConfig):
        super().__init__()
        self.n_heads, self.head_dim = cfg.n_heads, cfg.d_model // cfg.n_heads
        self.scale = self.head_dim ** -0.5
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model, bias=False)
        self.proj = nn.Linear(cfg.d_model, cfg.d_model, bias=False)
        self.dropout = cfg.dropout
        self.resid_drop = nn.Dropout(cfg.dropout)
        # Analysis only (benchmarks/icl_attention.py): keep the last query token's attention weights.
        self.keep_attention = False
        self.last_attention: Tensor | None = None  # (B, H, keys)

    def forward(self, x: Tensor, cos: Tensor, sin: Tensor, mask: Tensor | None, is_causal: bool,
                cache: KVCache | None, layer: int) -> Tensor:
        B, T, C = x.shape
        qkv = self.qkv(x).view(B, T, 3, self.n_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        qk = apply_rope(qkv[:2], cos, sin)  # q and k rotated in one call
        q, k, v = qk[0], qk[1], qkv[2]
        if cache is not None:
            k, v = cache.append(layer, k, v)
        p = self.dropout if self.training else 0.0
        if self.keep_attention:
            att = torch.matmul(q[:, :, -1:], k.transpose(-2, -1)) * self.scale  # the last token sees every key
            if mask is not None:
                att = att + mask[..., -1:, :].to(q.dtype)
            self.last_attention = att.softmax(-1)[:, :, 0].detach()
        if mask is None:  # fused kernels
            y = F.scaled_dot_product_attention(q, k, v, is_causal=is_causal, dropout_p=p)
        else:
            # With an additive mask the plain formulation is as fast as PyTorch's CPU kernel in float32 and
            # about twice as fast in bfloat16 (autocast), whose masked backward is slow.
            att = torch.matmul(q, k.transpose(-2, -1)) * self.scale + mask.to(q.dtype)
            att = F.dropout(att.softmax(-1), p, self.training)
            y = torch.matmul(att.to(v.dtype), v)
        return self.resid_drop(self.proj(y.transpose(1, 2).reshape(B, T, C)))


class SwiGLU(nn.Module):
    def __init__(self, cfg: DecoderConfig):
        super().__init__()
        self.hidden = cfg.ffn_hidden
        self.w_gate_up = nn.Linear(cfg.d_model, 2 * cfg.ffn_hidden, bias=False)  # one matmul for both
        self.w_down = nn.Linear(cfg.ffn_hidden, cfg.d_model, bias=False)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x: Tensor) -> Tensor:
        gate, up = self.w_gate_up(x).split(self.hidden, dim=-1)
        return self.drop(self.w_down(F.silu(gate) * up))


class Block(nn.Module):
    def __init__(self, cfg: DecoderConfig):
        super().__init__()
        self.attn_norm = RMSNorm(cfg.d_model, cfg.norm_eps)
        self.attn = Attention(cfg)
        self.ffn_norm = RMSNorm(cfg.d_model, cfg.norm_eps)
        self.ffn = SwiGLU(cfg)

    def forward(self, x: Tensor, cos: Tensor, sin: Tensor, mask: Tensor | None, is_causal: bool,
                cache: KVCache | None, layer: int) -> Tensor:
        x = x + self.attn(self.attn_norm(x), cos, sin, mask, is_causal, cache, layer)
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

    def new_cache(self, capacity: int | None = None) -> KVCache:
        return KVCache(self.cfg.n_layers, capacity)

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
        if T > 0:
            lo, hi = torch.aminmax(positions)
            if int(hi) >= self.cfg.max_seq_len:
                raise SequenceTooLongError(
                    f"token position {int(hi)} does not fit max_seq_len={self.cfg.max_seq_len}; "
                    "raise the decoder's max_seq_len (policy: --policy.max_seq_len) or shorten the sequence"
                )
            if int(lo) < 0:
                raise ValueError("position ids must be >= 0")
        cos = self.rope_cos[positions].unsqueeze(1)  # (B, 1, T, Dh/2)
        sin = self.rope_sin[positions].unsqueeze(1)
        mask, is_causal = self._attention_mask(valid, cache, B, T, x.device)

        h = self.drop(x)
        for i, block in enumerate(self.blocks):
            h = block(h, cos, sin, mask, is_causal, cache, i)
        return self.norm(h)

    @staticmethod
    def _attention_mask(valid: Tensor | None, cache: KVCache | None, B: int, T: int,
                        device) -> tuple[Tensor | None, bool]:
        """``(mask (B, 1, T, past+T) or None, is_causal)``; updates ``cache.valid``.

        Key j is visible to query i when j is valid and j <= i in token order; a query always sees itself.
        """
        past = cache.length if cache is not None else 0
        if valid is None:
            valid = torch.ones(B, T, dtype=torch.bool, device=device)
        all_valid = valid if past == 0 else torch.cat([cache.valid, valid], dim=1)
        if cache is not None:
            cache.valid = all_valid
        every_key_valid = bool(all_valid.all())
        if every_key_valid and past == 0:
            return None, True
        if every_key_valid and T == 1:
            return None, False
        q_idx = torch.arange(past, past + T, device=device)[:, None]
        k_idx = torch.arange(past + T, device=device)[None, :]
        mask = ((k_idx <= q_idx)[None] & all_valid[:, None, :]) | (k_idx == q_idx)[None]
        # Additive form: PyTorch's CPU attention is faster with a float mask than with a boolean one.
        bias = torch.zeros(mask.shape, device=device).masked_fill_(~mask, float("-inf"))
        return bias.unsqueeze(1), False


class RolloutContext:
    """Decoder context of a rollout: a prompt encoded once, then a sliding window of query steps.

    Training shows the model query windows of at most ``window_steps`` steps (``tokens_per_step`` tokens
    each: the observation's, then the action) after the prompt. A rollout that appended every step forever
    would soon show it histories it never saw, so: when the next tokens would make the window longer than
    ``tokens_per_step * window_steps - 1`` tokens (the last step's observation, without its action), the
    oldest steps are dropped -- half the window, or more if
    needed -- and the kept steps are re-encoded after the prompt with contiguous positions. The result is
    then exactly what a training window starting at the oldest kept step gives (tested), and the re-encoding
    costs about one extra token per step on average. ``window_steps=1`` keeps no query history at all.

    Tokens are appended aligned on steps: the first append after :meth:`start` is one observation's tokens;
    later appends are ``[previous action, observation]``.
    """

    def __init__(self, decoder: CausalDecoder, window_steps: int, tokens_per_step: int = 2):
        if window_steps < 1:
            raise ValueError(f"window_steps must be >= 1, got {window_steps}")
        if tokens_per_step < 2:
            raise ValueError(f"a step has at least an observation and an action token, got {tokens_per_step}")
        self.decoder, self.window_steps, self.tokens_per_step = decoder, window_steps, tokens_per_step
        self.max_query_tokens = tokens_per_step * window_steps - 1
        self.cache: KVCache | None = None

    @property
    def steps(self) -> int:
        """Query steps (observations) in the window."""
        return (self.query.shape[1] + 1) // self.tokens_per_step if self.cache is not None else 0

    @property
    def batch_size(self) -> int | None:
        return None if self.cache is None else self._prefix_pos.shape[0]

    def start(self, prefix: Tensor, prefix_valid: Tensor) -> None:
        """Encode the prompt tokens ``(B, P, D)`` (``prefix_valid (B, P)``) into a fresh cache."""
        self.cache = self.decoder.new_cache(capacity=prefix.shape[1] + self.max_query_tokens)
        self._prefix_len = prefix.shape[1]
        self._prefix_pos = prefix_valid.long().sum(1)  # next position after the prompt
        self.query = prefix.new_zeros(prefix.shape[0], 0, prefix.shape[2])  # kept query token embeddings
        if prefix.shape[1]:
            pos = (prefix_valid.long().cumsum(1) - 1).clamp(min=0)
            self.decoder(prefix, pos, prefix_valid, cache=self.cache)
        else:
            self.cache.valid = prefix_valid

    def append(self, x: Tensor) -> Tensor:
        """Append tokens ``(B, k, D)`` (all valid) and return their decoder outputs ``(B, k, D)``."""
        if self.cache is None:
            raise RuntimeError("RolloutContext.append before start()")
        B, k, _ = x.shape
        q = self.query.shape[1]
        if q + k > self.max_query_tokens:
            self._drop_oldest(q + k - self.max_query_tokens)
            q = self.query.shape[1]
            if q + k > self.max_query_tokens:  # more new steps than the window holds: keep the newest
                x = x[:, q + k - self.max_query_tokens:]
                k = x.shape[1]
        pos = self._prefix_pos[:, None] + q + torch.arange(k, device=x.device)[None]
        out = self.decoder(x, pos, torch.ones(B, k, dtype=torch.bool, device=x.device), cache=self.cache)
        self.query = torch.cat([self.query, x], dim=1)
        return out

    def _drop_oldest(self, need: int) -> None:
        """Drop whole steps (``tokens_per_step`` tokens) from the front of the window -- at least ``need`` tokens, at least
        half the window -- and re-encode the rest after the prompt."""
        q, S = self.query.shape[1], self.tokens_per_step
        steps = (q + 1) // S  # the window starts with an observation, ends with one (no action)
        drop_steps = min(steps, max(self.window_steps // 2, -(-need // S)))
        kept = self.query[:, S * drop_steps:]
        self.cache.keep(torch.arange(self._prefix_len, device=kept.device))
        self.query = kept[:, :0]
        if kept.shape[1]:
            B, t, _ = kept.shape
            pos = self._prefix_pos[:, None] + torch.arange(t, device=kept.device)[None]
            self.decoder(kept, pos, torch.ones(B, t, dtype=torch.bool, device=kept.device), cache=self.cache)
            self.query = kept
