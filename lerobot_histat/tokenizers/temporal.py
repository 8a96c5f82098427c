"""HiST-AT's temporal decoder (paper III-B, "spatiotemporal reconstruction")."""

from __future__ import annotations

from torch import Tensor, nn

from lerobot_histat.tokenizers.layers import build_mlp
from lerobot_histat.tokenizers.losses import LossPart, reduce_rows


class TemporalDecoder(nn.Sequential):
    """Predicts each action's normalised timestamp in [0, 1] from its latent: an MLP with two hidden
    layers and a sigmoid output. Its loss ``temp = mean_k (t^_k - t_k)^2`` (eq. 8) is weighted by
    ``loss_weight`` (the paper's lambda_temp = 0.02).

    A ``Sequential`` (not a wrapper) so its parameters keep the ``temporal_decoder.<i>.*`` names of
    saved checkpoints.
    """

    def __init__(self, dim: int, hidden_dim: int = 64, loss_weight: float = 0.02):
        super().__init__(*build_mlp([dim, hidden_dim, hidden_dim, 1], final_activation="sigmoid"))
        self.loss_weight = loss_weight

    def loss(self, latents: Tensor, targets: Tensor, weights: Tensor | None) -> LossPart:
        """``temp`` for latents ``(N, dim)`` and target timestamps ``(N,)``; ``weights`` exclude padding."""
        t_hat = self(latents).squeeze(-1)
        temp = reduce_rows((t_hat - targets.to(t_hat.dtype)).pow(2), weights)
        return LossPart.single("temp", temp, self.loss_weight, {"temp_mse": temp})
