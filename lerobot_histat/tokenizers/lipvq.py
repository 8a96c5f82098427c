"""LipVQ-VAE action tokenizer (Vuong et al. 2025), HiST-AT's single-level baseline.

As :mod:`~lerobot_histat.tokenizers.vq` but the projection to the latent is a Lipschitz layer
(``f_psi``, eq. 2 of HiST-AT) followed by a sigmoid, and the loss adds ``lambda_reg * softplus(c)``
(the Lipschitz regulariser). Unlike the public LipVQ-VAE code, the quantizer has a straight-through
estimator (so the reconstruction trains the encoder and ``f_psi``), the regulariser is actually in the
loss, and ``c`` starts at the largest absolute row sum instead of 1 (see
:mod:`~lerobot_histat.tokenizers.lipschitz`).
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor, nn

from lerobot_histat.tokenizers import register_tokenizer
from lerobot_histat.tokenizers.lipschitz import LIPSCHITZ_MODES, LipschitzMLP
from lerobot_histat.tokenizers.vq import FlatVQTokenizer, VQConfig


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
class LipVQVAETokenizer(FlatVQTokenizer):
    config_class = LipVQConfig
    config: LipVQConfig

    def _build_projection(self) -> nn.Module:
        c = self.config
        return LipschitzMLP([c.encoder_dims[-1], c.latent_dim], final_activation="sigmoid",
                            mode=c.lipschitz_mode)

    @property
    def f_psi(self) -> LipschitzMLP:
        return self.project

    def _extra_losses(self) -> dict[str, Tensor]:
        return {"reg": self.project.lipschitz_bound()}

    def _weighted_extra(self, losses: dict[str, Tensor]) -> Tensor:
        return self.config.lambda_reg * losses["reg"]
