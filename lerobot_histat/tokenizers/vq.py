"""VQ-VAE action tokenizer (van den Oord et al. 2017), the flat-codebook baseline.

``x -> encoder (Linear(A,64)-GELU-Linear(64,128)-GELU) -> Linear(128, latent) -> nearest of n_codes
codes (straight-through) -> decoder (Linear(latent,64)-GELU-Linear(64,128)-GELU-Linear(128,A))``.

Loss: ``L_spat + beta (L_commit + L_codebook)`` with ``beta = 0.25`` (squared L2 per action, averaged
over non-padded actions, as HiST-AT); the codebook level carries ``beta``. Codes ``(B, S, 1)``;
embeddings are the quantized latents the decoder reads. The pipeline is
:class:`~lerobot_histat.tokenizers.autoencoder.QuantizedAutoencoder`; LipVQ-VAE only swaps the
projection.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import nn

from lerobot_histat.tokenizers.base import register_tokenizer
from lerobot_histat.tokenizers.autoencoder import CodebookConfig, QuantizedAutoencoder
from lerobot_histat.tokenizers.quantize import VectorQuantizer


@dataclass
class VQConfig(CodebookConfig):
    latent_dim: int = 208
    n_codes: int = 1024
    beta: float = 0.25  # weight of commitment + codebook losses


@register_tokenizer("vq")
class VQVAETokenizer(QuantizedAutoencoder):
    config_class = VQConfig
    config: VQConfig

    def _build_latent(self) -> None:
        c = self.config
        self.project = self._build_projection()
        self.quantizer = VectorQuantizer(c.latent_dim, c.n_codes, commit_weight=c.beta, codebook_weight=c.beta,
                                         **c.codebook_kwargs())

    def _build_projection(self) -> nn.Module:
        return nn.Linear(self.config.encoder_dims[-1], self.config.latent_dim)

    @property
    def embedding_dim(self) -> int:
        return self.config.latent_dim
