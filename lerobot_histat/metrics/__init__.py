"""Evaluation metrics: latent smoothness of tokenizers (re-exported here), success-rate intervals
(``stats``), prompt following and validation loss (import those submodules directly)."""

from lerobot_histat.metrics.smoothness import (
    least_energy_smoothness,
    lipvq_smoothness,
    tokenizer_latents,
    tokenizer_smoothness,
)

__all__ = ["least_energy_smoothness", "lipvq_smoothness", "tokenizer_latents", "tokenizer_smoothness"]
