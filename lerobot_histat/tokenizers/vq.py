"""VQ-VAE action tokenizer (van den Oord et al. 2017), the flat-codebook baseline.

``x -> encoder (Linear(A,64)-GELU-Linear(64,128)-GELU) -> Linear(128, latent) -> nearest of n_codes
codes (straight-through) -> decoder (Linear(latent,64)-GELU-Linear(64,128)-GELU-Linear(128,A))``.

Loss: ``L_spat + beta (L_commit + L_codebook)`` with ``beta = 0.25`` (squared L2 per action, averaged
over non-padded actions, as HiST-AT). Codes ``(B, S, 1)``; embeddings are the quantized latents the
decoder reads. :class:`FlatVQTokenizer` is shared with LipVQ-VAE, which only swaps the projection.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from lerobot_histat.tokenizers import register_tokenizer
from lerobot_histat.tokenizers.base import ActionTokenizer, TokenizerConfig, TokenizerOutput
from lerobot_histat.tokenizers.histat import check_codes
from lerobot_histat.tokenizers.layers import build_mlp, matmul_macs, reduce_rows, sq_norm_rows, valid_weights
from lerobot_histat.tokenizers.quantize import CODEBOOK_INITS, VectorQuantizer


@dataclass
class VQConfig(TokenizerConfig):
    encoder_dims: list[int] = field(default_factory=lambda: [64, 128])
    latent_dim: int = 208
    n_codes: int = 1024
    beta: float = 0.25  # weight of commitment + codebook losses
    codebook_init: str = "random"
    # Dead-code re-seeding: a code whose EMA usage share falls below this fraction of a uniform share
    # is replaced by a random batch latent (0 disables). Decay 0.8 as HVQ. On the synthetic data of
    # tests/test_vq_tokenizers.py thresholds 0.05-0.2 differed within seed noise; 0 (off) collapsed
    # HiST-AT to 4 of 64 / 3 of 16 codes and doubled its reconstruction error.
    dead_code_threshold: float = 0.1
    ema_decay: float = 0.8

    def __post_init__(self) -> None:
        if self.codebook_init not in CODEBOOK_INITS:
            raise ValueError(f"{type(self).__name__}.codebook_init={self.codebook_init!r} is not one of "
                             f"{CODEBOOK_INITS}")


class FlatVQTokenizer(ActionTokenizer):
    """Encoder -> projection -> one VQ codebook -> decoder. Subclasses build ``self.project``."""

    config: VQConfig

    def __init__(self, config: VQConfig):
        super().__init__(config)
        c = config
        self.encoder = build_mlp([c.action_dim, *c.encoder_dims], final_activation="gelu")
        self.project = self._build_projection()
        self.quantizer = VectorQuantizer(c.latent_dim, c.n_codes, dead_code_threshold=c.dead_code_threshold,
                                         ema_decay=c.ema_decay, init=c.codebook_init)
        self.decoder = build_mlp([c.latent_dim, *reversed(c.encoder_dims), c.action_dim])

    def _build_projection(self) -> nn.Module:
        return nn.Linear(self.config.encoder_dims[-1], self.config.latent_dim)

    def _extra_losses(self) -> dict[str, Tensor]:
        return {}

    def _weighted_extra(self, losses: dict[str, Tensor]) -> Tensor | float:
        return 0.0

    @property
    def embedding_dim(self) -> int:
        return self.config.latent_dim

    def forward(self, actions: Tensor, timestamps: Tensor | None = None,
                action_is_pad: Tensor | None = None) -> TokenizerOutput:
        self.check_actions(actions, timestamps)
        b, s, a = actions.shape
        x = actions.reshape(b * s, a)
        w = valid_weights(action_is_pad, b, s, type(self).__name__)
        out = self.quantizer(self.project(self.encoder(x)), w)
        recon = self.decoder(out.quantized)
        losses = {"commit": out.commit_loss, "codebook": out.codebook_loss,
                  "spat": reduce_rows(sq_norm_rows(recon - x), w), **self._extra_losses()}
        loss = losses["spat"] + self.config.beta * (losses["commit"] + losses["codebook"])
        loss = loss + self._weighted_extra(losses)
        with torch.no_grad():
            metrics = {"recon_mse": float(reduce_rows((recon - x).pow(2).mean(-1), w)),
                       "usage": float(out.usage), "perplexity": float(out.perplexity)}
            if "reg" in losses:
                metrics["lipschitz"] = float(losses["reg"])
        return TokenizerOutput(embeddings=out.quantized.reshape(b, s, -1),
                               reconstruction=recon.reshape(b, s, a),
                               loss=loss, losses=losses, metrics=metrics, codes=out.indices.reshape(b, s, 1))

    def encode(self, actions: Tensor, timestamps: Tensor | None = None) -> Tensor:
        self.check_actions(actions, timestamps)
        b, s, a = actions.shape
        v = self.project(self.encoder(actions.reshape(b * s, a)))
        q = self.quantizer.lookup(self.quantizer.nearest(v))
        if torch.is_grad_enabled():
            q = v + (q - v).detach()
        return q.reshape(b, s, -1)

    def decode(self, codes: Tensor) -> Tensor:
        check_codes(type(self).__name__, codes, 1, (self.config.n_codes,))
        b, s, _ = codes.shape
        return self.decoder(self.quantizer.lookup(codes.reshape(-1))).reshape(b, s, self.config.action_dim)

    def flops_per_action(self, training: bool = False) -> int:
        """2 x MACs per action (rule as :meth:`HiSTATTokenizer.flops_per_action`): encode = encoder +
        projection + ``latent_dim * n_codes`` search; training = 3x (encoder, projection, decoder) +
        search."""
        c = self.config
        search = c.latent_dim * c.n_codes
        enc = matmul_macs(self.encoder) + matmul_macs(self.project)
        if not training:
            return 2 * (enc + search)
        return 2 * (3 * (enc + matmul_macs(self.decoder)) + search)


@register_tokenizer("vq")
class VQVAETokenizer(FlatVQTokenizer):
    config_class = VQConfig
