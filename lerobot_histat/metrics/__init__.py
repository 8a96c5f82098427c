"""Evaluation metrics that are not success rates (latent smoothness of tokenizers)."""

from lerobot_histat.metrics.smoothness import (
    least_energy_smoothness,
    lipvq_smoothness,
    tokenizer_latents,
    tokenizer_smoothness,
)

__all__ = ["least_energy_smoothness", "lipvq_smoothness", "tokenizer_latents", "tokenizer_smoothness"]
