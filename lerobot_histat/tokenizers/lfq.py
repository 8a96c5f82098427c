"""LFQ-VAE action tokenizer: lookup-free quantization (Yu et al. 2024, MAGVIT-v2) of action latents.

``x -> encoder -> Linear(128, n_bits) -> sign per dimension (straight-through) -> decoder``. The
implicit codebook has ``2^n_bits`` codes (default 10 bits = 1024, the size of the VQ baselines); the
code index is the integer whose bits are the signs. Loss:
``L_spat + beta L_commit + entropy_weight (H_per_sample - diversity_weight H_codebook)``, with
``beta = 0.25`` and ``entropy_weight = 0.1`` as MAGVIT-v2 / vector-quantize-pytorch; the quantizer
carries all three weights. (LipVQ-VAE's "LFQ-VAE" baseline only normalises to the unit sphere; this one
really is lookup-free.)
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import nn

from lerobot_histat.tokenizers.base import register_tokenizer
from lerobot_histat.tokenizers.autoencoder import AutoencoderConfig, QuantizedAutoencoder
from lerobot_histat.tokenizers.quantize import LookupFreeQuantizer


@dataclass
class LFQConfig(AutoencoderConfig):
    n_bits: int = 10
    beta: float = 0.25  # commitment weight
    entropy_weight: float = 0.1
    diversity_weight: float = 1.0
    temperature: float = 0.01


@register_tokenizer("lfq")
class LFQVAETokenizer(QuantizedAutoencoder):
    config_class = LFQConfig
    config: LFQConfig

    def _build_latent(self) -> None:
        c = self.config
        self.project = nn.Linear(c.encoder_dims[-1], c.n_bits)
        self.quantizer = LookupFreeQuantizer(c.n_bits, temperature=c.temperature,
                                             diversity_weight=c.diversity_weight, commit_weight=c.beta,
                                             entropy_weight=c.entropy_weight)

    @property
    def embedding_dim(self) -> int:
        return self.config.n_bits
