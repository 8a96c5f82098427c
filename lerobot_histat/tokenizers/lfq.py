"""LFQ-VAE action tokenizer: lookup-free quantization (Yu et al. 2024, MAGVIT-v2) of action latents.

``x -> encoder -> Linear(128, n_bits) -> sign per dimension (straight-through) -> decoder``. The
implicit codebook has ``2^n_bits`` codes (default 10 bits = 1024, the size of the VQ baselines); the
code index is the integer whose bits are the signs. Loss:
``L_spat + beta L_commit + entropy_weight (H_per_sample - diversity_weight H_codebook)``, with
``beta = 0.25`` and ``entropy_weight = 0.1`` as MAGVIT-v2 / vector-quantize-pytorch. (LipVQ-VAE's
"LFQ-VAE" baseline only normalises to the unit sphere; this one really is lookup-free.)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from lerobot_histat.tokenizers import register_tokenizer
from lerobot_histat.tokenizers.base import ActionTokenizer, TokenizerConfig, TokenizerOutput
from lerobot_histat.tokenizers.histat import check_codes
from lerobot_histat.tokenizers.layers import build_mlp, matmul_macs, reduce_rows, sq_norm_rows, valid_weights
from lerobot_histat.tokenizers.quantize import LookupFreeQuantizer


@dataclass
class LFQConfig(TokenizerConfig):
    encoder_dims: list[int] = field(default_factory=lambda: [64, 128])
    n_bits: int = 10
    beta: float = 0.25  # commitment weight
    entropy_weight: float = 0.1
    diversity_weight: float = 1.0
    temperature: float = 0.01


@register_tokenizer("lfq")
class LFQVAETokenizer(ActionTokenizer):
    config_class = LFQConfig
    config: LFQConfig

    def __init__(self, config: LFQConfig):
        super().__init__(config)
        c = config
        self.encoder = build_mlp([c.action_dim, *c.encoder_dims], final_activation="gelu")
        self.project = nn.Linear(c.encoder_dims[-1], c.n_bits)
        self.quantizer = LookupFreeQuantizer(c.n_bits, temperature=c.temperature,
                                             diversity_weight=c.diversity_weight)
        self.decoder = build_mlp([c.n_bits, *reversed(c.encoder_dims), c.action_dim])

    @property
    def embedding_dim(self) -> int:
        return self.config.n_bits

    def forward(self, actions: Tensor, timestamps: Tensor | None = None,
                action_is_pad: Tensor | None = None) -> TokenizerOutput:
        self.check_actions(actions, timestamps)
        c = self.config
        b, s, a = actions.shape
        x = actions.reshape(b * s, a)
        w = valid_weights(action_is_pad, b, s, type(self).__name__)
        out = self.quantizer(self.project(self.encoder(x)), w)
        recon = self.decoder(out.quantized)
        losses = {"commit": out.commit_loss, "spat": reduce_rows(sq_norm_rows(recon - x), w)}
        loss = losses["spat"] + c.beta * losses["commit"]
        metrics: dict[str, float] = {}
        if out.extra_losses:
            losses["entropy"] = out.extra_losses["entropy"]
            loss = loss + c.entropy_weight * losses["entropy"]
            metrics.update(per_sample_entropy=float(out.extra_losses["per_sample_entropy"]),
                           codebook_entropy=float(out.extra_losses["codebook_entropy"]))
        with torch.no_grad():
            metrics.update(recon_mse=float(reduce_rows((recon - x).pow(2).mean(-1), w)),
                           usage=float(out.usage), perplexity=float(out.perplexity))
        return TokenizerOutput(embeddings=out.quantized.reshape(b, s, -1),
                               reconstruction=recon.reshape(b, s, a),
                               loss=loss, losses=losses, metrics=metrics, codes=out.indices.reshape(b, s, 1))

    def encode(self, actions: Tensor, timestamps: Tensor | None = None) -> Tensor:
        self.check_actions(actions, timestamps)
        b, s, a = actions.shape
        v = self.project(self.encoder(actions.reshape(b * s, a)))
        q = torch.where(v > 0, 1.0, -1.0).to(v.dtype)
        if torch.is_grad_enabled():
            q = v + (q - v).detach()
        return q.reshape(b, s, -1)

    def decode(self, codes: Tensor) -> Tensor:
        check_codes(type(self).__name__, codes, 1, (self.quantizer.n_codes,))
        b, s, _ = codes.shape
        bits = self.quantizer.indices_to_codes(codes.reshape(-1)).to(self.project.weight.dtype)
        return self.decoder(bits).reshape(b, s, self.config.action_dim)

    def flops_per_action(self, training: bool = False) -> int:
        """2 x MACs per action (rule as :meth:`HiSTATTokenizer.flops_per_action`): encode = encoder +
        projection (the sign needs no search); training = 3x (encoder, projection, decoder, and the
        ``n_bits x 2^n_bits`` entropy logits, which are differentiated)."""
        c = self.config
        enc = matmul_macs(self.encoder) + matmul_macs(self.project)
        if not training:
            return 2 * enc
        return 2 * 3 * (enc + matmul_macs(self.decoder) + c.n_bits * self.quantizer.n_codes)
