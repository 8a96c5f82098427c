"""Exponential moving average of a model's weights (the copy rollouts use when ``ema_decay > 0``)."""

from __future__ import annotations

import torch
from torch import nn


@torch.no_grad()
def ema_update(ema: nn.Module, model: nn.Module, n_updates: int, max_decay: float) -> None:
    """Move ``ema``'s parameters towards ``model``'s; buffers (codebook usage, fitted tokenizer state) are copied.

    The decay warms up as ``min(max_decay, (1 + n) / (10 + n))`` so that early averages are not dominated by
    the random initialisation.
    """
    decay = min(max_decay, (1 + n_updates) / (10 + n_updates))
    for p_ema, p in zip(ema.parameters(), model.parameters(), strict=True):
        p_ema.lerp_(p.detach(), 1.0 - decay)
    for b_ema, b in zip(ema.buffers(), model.buffers(), strict=True):
        b_ema.copy_(b)
