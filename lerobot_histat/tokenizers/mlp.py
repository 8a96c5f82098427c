"""MLP action tokenizer: ICRT's action encoder (Fu et al. 2024), the paper's "MLP" baseline.

ICRT embeds each action with a small MLP (``Linear -> GELU -> Linear``) straight into the transformer's
token space; it has no codebook and no decoder, so ``codes`` is ``None``.

To honour the :class:`ActionTokenizer` interface (``reconstruction`` and ``decode``) this module adds a
small decoder ``Linear -> GELU -> Linear`` that is trained on **detached** embeddings. Why detached: in
ICRT nothing but the policy's own loss shapes the action encoder; a reconstruction gradient flowing
into the encoder would turn the baseline into an autoencoder and change what the paper compares. So
the tokenizer's own ``loss`` trains only the decoder, and the encoder learns only through whatever
gradient the policy sends back through ``embeddings``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor, nn

from lerobot_histat.tokenizers.base import (
    ActionTokenizer,
    register_tokenizer,
    TokenizerConfig,
    TokenizerOutput,
)
from lerobot_histat.tokenizers.layers import build_mlp
from lerobot_histat.tokenizers.losses import reduce_rows, valid_weights


@dataclass
class MLPConfig(TokenizerConfig):
    trained_by_policy: ClassVar[bool] = True
    # Width of the per-action embedding (208 = HiST-AT's latent size, so the policy's projection
    # into the transformer has the same shape for every tokenizer).
    embed_dim: int = 208
    hidden_dim: int = 208
    decoder_hidden_dim: int = 128
    # Weight of the (decoder-only) reconstruction loss in ``loss``.
    recon_weight: float = 1.0

    def __post_init__(self) -> None:
        for name in ("action_dim", "embed_dim", "hidden_dim", "decoder_hidden_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"MLPConfig.{name} must be >= 1, got {getattr(self, name)}")


def linear_flops(shapes: list[tuple[int, int]]) -> int:
    """FLOPs of a stack of linear layers for one input row: 2 * in * out per layer (multiply + add)."""
    return sum(2 * i * o for i, o in shapes)


def masked_mse(pred: Tensor, target: Tensor, action_is_pad: Tensor | None, name: str) -> Tensor:
    """Mean squared error over the non-padded actions (``action_is_pad`` ``(B, S)``, True = padding);
    an all-padding batch gives 0 (still with a graph, so ``backward`` works)."""
    b, s = pred.shape[:2]
    return reduce_rows((pred - target).pow(2).mean(-1).reshape(-1), valid_weights(action_is_pad, b, s, name))


@register_tokenizer("mlp")
class MLPTokenizer(ActionTokenizer):
    """Continuous per-action embedding; see the module docstring for the detached decoder."""

    config_class = MLPConfig

    def __init__(self, config: MLPConfig):
        super().__init__(config)
        # ICRT's action encoder: Linear -> GELU -> Linear.
        self.encoder = build_mlp([config.action_dim, config.hidden_dim, config.embed_dim])
        self.decoder = build_mlp([config.embed_dim, config.decoder_hidden_dim, config.action_dim])

    @property
    def embedding_dim(self) -> int:
        return self.config.embed_dim

    def forward(self, actions: Tensor, timestamps: Tensor | None = None,
                action_is_pad: Tensor | None = None) -> TokenizerOutput:
        self.check_actions(actions, timestamps)
        embeddings = self.encoder(actions)
        # Detached: the decoder must not shape the encoder (ICRT has no decoder at all).
        reconstruction = self.decoder(embeddings.detach())
        recon = masked_mse(reconstruction, actions, action_is_pad, type(self).__name__)
        losses = {"reconstruction": recon}
        return TokenizerOutput(
            embeddings=embeddings,
            reconstruction=reconstruction,
            loss=self.config.recon_weight * recon,
            losses=losses,
            metrics={"recon_mse": float(recon.detach())},
            codes=None,
        )

    def encode(self, actions: Tensor, timestamps: Tensor | None = None) -> Tensor:
        self.check_actions(actions, timestamps)
        return self.encoder(actions)

    def decode(self, codes_or_embeddings: Tensor) -> Tensor:
        if codes_or_embeddings.shape[-1] != self.config.embed_dim:
            raise ValueError(
                f"MLPTokenizer.decode expects embeddings with last dimension embed_dim={self.config.embed_dim}, "
                f"got shape {tuple(codes_or_embeddings.shape)}; pass TokenizerOutput.embeddings."
            )
        return self.decoder(codes_or_embeddings)

    def flops_per_action(self, training: bool) -> int:
        """FLOPs per action, 2 * multiply-adds of the linear layers (activations and biases ignored).

        Encode: the encoder forward. Training step (the tokenizer's own loss): encoder forward (no
        gradient reaches it, the decoder reads detached embeddings) + decoder forward + decoder backward,
        where a layer's backward costs 1x its forward for the weight gradient plus 1x for the input
        gradient unless its input needs no gradient (the decoder's first layer).
        """
        c = self.config
        enc = [(c.action_dim, c.hidden_dim), (c.hidden_dim, c.embed_dim)]
        dec = [(c.embed_dim, c.decoder_hidden_dim), (c.decoder_hidden_dim, c.action_dim)]
        if not training:
            return linear_flops(enc)
        dec_fwd = linear_flops(dec)
        dec_bwd = 2 * dec_fwd - linear_flops(dec[:1])  # no input gradient into detached embeddings
        return linear_flops(enc) + dec_fwd + dec_bwd
