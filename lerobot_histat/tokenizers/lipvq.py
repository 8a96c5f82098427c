"""LipVQ-VAE action tokenizer (Vuong et al. 2025), HiST-AT's single-level baseline.

As :mod:`~lerobot_histat.tokenizers.vq` but the projection to the latent is a Lipschitz layer
(``f_psi``, eq. 2 of HiST-AT) followed by a sigmoid, and the loss adds ``lambda_reg * softplus(c)``
(the Lipschitz regulariser, term ``reg``). Unlike the public LipVQ-VAE code, the quantizer has a
straight-through estimator (so the reconstruction trains the encoder and ``f_psi``), the regulariser
is actually in the loss, and ``c`` starts at the largest absolute row sum instead of 1 (see
:mod:`~lerobot_histat.tokenizers.lipschitz`).
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot_histat.tokenizers.base import register_tokenizer
from lerobot_histat.tokenizers.lipschitz import LIPSCHITZ_MODES, LipschitzMLP
from lerobot_histat.tokenizers.vq import VQConfig, VQVAETokenizer


@dataclass
class LipVQConfig(VQConfig):
    lipschitz_mode: str = "paper"  # "paper" (eq. 2) or "liu" (LipVQ-VAE's own min(1, ...) form)
    lambda_reg: float = 1e-4  # same reasoning as HiSTATConfig.lambda_reg

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.lipschitz_mode not in LIPSCHITZ_MODES:
            raise ValueError(
                f"LipVQConfig.lipschitz_mode={self.lipschitz_mode!r} is not one of {LIPSCHITZ_MODES}"
            )


@register_tokenizer("lipvq")
class LipVQVAETokenizer(VQVAETokenizer):
    config_class = LipVQConfig
    config: LipVQConfig

    def _build_projection(self) -> LipschitzMLP:
        c = self.config
        return LipschitzMLP([c.encoder_dims[-1], c.latent_dim], final_activation="sigmoid",
                            mode=c.lipschitz_mode, reg_weight=c.lambda_reg)

    @property
    def f_psi(self) -> LipschitzMLP:
        return self.project

    @property
    def regularised(self) -> dict[str, LipschitzMLP]:
        return {"": self.project}
