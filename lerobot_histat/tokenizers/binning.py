"""Uniform binning (RT-1, Brohan et al. 2022), the paper's "Bin" baseline.

Each action dimension is cut into ``n_bins`` (256) uniform bins between its minimum and maximum over
the training actions (``fit``). An action becomes ``action_dim`` bin indices (``codes``
``(B, S, action_dim)`` long); values outside the fitted range are clamped into the first/last bin.
Reconstruction is the bin centre, so for in-range values the error is at most half a bin width,
``(max - min) / (2 * n_bins)`` per dimension.

Per-action embedding: one learned vector per (dimension, bin) pair, **summed** over the dimensions.
Why sum rather than concat -> linear: a sum of per-dimension embeddings *is* a linear map of the
concatenated one-hot codes, so it has the same expressive power as concat -> linear at a fraction of
the cost and with no extra layer; RT-1 itself feeds the per-dimension tokens separately, which the
one-token-per-action ICRT sequence cannot do. The embedding table is learned by the policy's loss;
the tokenizer itself has nothing to learn by gradient, so its ``loss`` is a 0-tensor that still keeps
a graph path through the embeddings (``backward`` works, gradients are zero).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor, nn

from lerobot_histat.tokenizers.base import (
    ActionTokenizer,
    register_tokenizer,
    TokenizerConfig,
    TokenizerInputError,
    TokenizerOutput,
)
from lerobot_histat.tokenizers.losses import reduce_rows, valid_weights

logger = logging.getLogger(__name__)

# A dimension whose fitted range is narrower than this (a constant dimension) gets this range, so the
# bin width is never zero (a zero width would divide by zero when quantising).
MIN_RANGE = 1e-6


@dataclass
class BinningConfig(TokenizerConfig):
    n_bins: int = 256
    embed_dim: int = 208
    trained_by_policy: ClassVar[bool] = True

    def __post_init__(self) -> None:
        if self.n_bins < 2:
            raise ValueError(f"BinningConfig.n_bins must be >= 2, got {self.n_bins}")
        for name in ("action_dim", "embed_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"BinningConfig.{name} must be >= 1, got {getattr(self, name)}")


@register_tokenizer("bin")
class BinningTokenizer(ActionTokenizer):
    """Per-dimension uniform bins from dataset statistics; see the module docstring."""

    config_class = BinningConfig
    requires_fit = True

    def __init__(self, config: BinningConfig):
        super().__init__(config)
        d = config.action_dim
        # Fitted state lives in buffers so the policy's safetensors file carries it.
        self.register_buffer("action_min", torch.zeros(d))
        self.register_buffer("action_max", torch.ones(d))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.uint8))
        self.embedding = nn.Embedding(d * config.n_bins, config.embed_dim)
        # Row offset of each dimension's block of bins in the shared table.
        self.register_buffer("dim_offset", torch.arange(d) * config.n_bins, persistent=False)

    @property
    def embedding_dim(self) -> int:
        return self.config.embed_dim

    @property
    def is_fitted(self) -> bool:
        return bool(self.fitted.item())

    @property
    def bin_width(self) -> Tensor:
        """Per-dimension bin width ``(action_dim,)``."""
        return (self.action_max - self.action_min).clamp(min=MIN_RANGE) / self.config.n_bins

    @torch.no_grad()
    def fit(self, actions: Tensor, episode_index: Tensor | None = None) -> None:
        """Store per-dimension min/max of the training actions ``(N, action_dim)``."""
        actions = torch.as_tensor(actions)
        if actions.ndim != 2 or actions.shape[-1] != self.config.action_dim or actions.shape[0] < 1:
            raise TokenizerInputError(
                f"BinningTokenizer.fit: expected actions of shape (N >= 1, {self.config.action_dim}), got "
                f"{tuple(actions.shape)}; flatten episodes with actions.reshape(-1, action_dim)."
            )
        if not torch.isfinite(actions).all():
            raise TokenizerInputError(
                "BinningTokenizer.fit: actions contain NaN or inf; clean the dataset before fitting."
            )
        actions = actions.to(self.action_min)
        self.action_min.copy_(actions.min(dim=0).values)
        self.action_max.copy_(actions.max(dim=0).values)
        narrow = ((self.action_max - self.action_min) < MIN_RANGE).nonzero().flatten().tolist()
        if narrow:
            logger.warning("BinningTokenizer.fit: dimensions %s are constant; using a range of %g there",
                           narrow, MIN_RANGE)
        self.fitted.fill_(1)

    def quantise(self, actions: Tensor) -> Tensor:
        """Bin indices ``(..., action_dim)`` long; out-of-range values are clamped to the edge bins."""
        idx = torch.floor((actions - self.action_min) / self.bin_width)
        return idx.clamp_(0, self.config.n_bins - 1).long()

    def forward(self, actions: Tensor, timestamps: Tensor | None = None,
                action_is_pad: Tensor | None = None) -> TokenizerOutput:
        self.check_actions(actions, timestamps)
        codes = self.quantise(actions)
        embeddings = self.embed_codes(codes)
        with torch.no_grad():
            reconstruction = self.decode(codes)
            err = (reconstruction - actions).pow(2).mean(-1).reshape(-1)
            recon = float(reduce_rows(err, valid_weights(action_is_pad, *actions.shape[:2], type(self).__name__)))
            usage = codes.reshape(-1, self.config.action_dim)
            used = sum(int(torch.unique(usage[:, j]).numel()) for j in range(self.config.action_dim))
        return TokenizerOutput(
            embeddings=embeddings,
            reconstruction=reconstruction,
            # Nothing to learn here by gradient; keep a graph path so loss.backward() works.
            loss=embeddings.sum() * 0.0,
            losses={},
            metrics={"recon_mse": recon, "bin_usage": used / (self.config.action_dim * self.config.n_bins)},
            codes=codes,
        )

    def embed_codes(self, codes: Tensor) -> Tensor:
        """Sum over dimensions of the (dimension, bin) embeddings: ``(..., action_dim)`` -> ``(..., embed_dim)``."""
        return self.embedding(codes + self.dim_offset).sum(dim=-2)

    def encode(self, actions: Tensor, timestamps: Tensor | None = None) -> Tensor:
        self.check_actions(actions, timestamps)
        return self.embed_codes(self.quantise(actions))

    def decode(self, codes_or_embeddings: Tensor) -> Tensor:
        """Bin centres ``(..., action_dim)`` from bin indices ``(..., action_dim)``."""
        codes = codes_or_embeddings
        if codes.dtype.is_floating_point or codes.shape[-1] != self.config.action_dim:
            raise ValueError(
                "BinningTokenizer.decode expects integer bin indices of shape (..., action_dim="
                f"{self.config.action_dim}), got {codes.dtype} {tuple(codes.shape)}; pass TokenizerOutput.codes."
            )
        if (codes < 0).any() or (codes >= self.config.n_bins).any():
            raise ValueError(f"BinningTokenizer.decode: bin indices must lie in [0, {self.config.n_bins - 1}]")
        return self.action_min + (codes.to(self.action_min.dtype) + 0.5) * self.bin_width

    def flops_per_action(self, training: bool) -> int:
        """FLOPs per action: quantising costs 4 per dimension (subtract, divide, floor, clamp) and the
        embedding sum ``action_dim * embed_dim`` additions (lookups are memory reads, not FLOPs). The
        training step adds the backward of the sum, a scatter-add of ``action_dim * embed_dim`` values.
        There are no matrix multiplies, hence no multiply-add term."""
        c = self.config
        fwd = 4 * c.action_dim + c.action_dim * c.embed_dim
        return fwd + (c.action_dim * c.embed_dim if training else 0)
