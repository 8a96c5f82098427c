"""Shared building blocks of the learned tokenizers: plain MLP builders, masked loss reduction and
FLOP counting.

Kept separate from the tokenizers so HiST-AT and its baselines (VQ-VAE, LipVQ-VAE, LFQ-VAE) use the
very same encoder/decoder shapes, the same loss reduction and the same counting rule.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from lerobot_histat.tokenizers.base import TokenizerInputError

_ACTIVATIONS: dict[str, type[nn.Module]] = {
    "gelu": nn.GELU,
    "relu": nn.ReLU,
    "tanh": nn.Tanh,
    "sigmoid": nn.Sigmoid,
    "leaky_relu": nn.LeakyReLU,
}


def activation(name: str | None) -> nn.Module:
    """An activation module by name (``None`` -> identity)."""
    if name is None:
        return nn.Identity()
    try:
        return _ACTIVATIONS[name]()
    except KeyError as e:
        raise ValueError(f"unknown activation {name!r}; choose one of {sorted(_ACTIVATIONS)}") from e


def build_mlp(dims: Sequence[int], hidden_activation: str = "gelu",
              final_activation: str | None = None) -> nn.Sequential:
    """``Linear(d0,d1)-act-Linear(d1,d2)-...-Linear(d_{n-1},d_n)[-final]``.

    ``build_mlp([7, 64, 128], final_activation="gelu")`` is LipVQ-VAE's encoder
    (Linear(act,64)-GELU-Linear(64,128)-GELU); ``build_mlp([208, 64, 128, 7])`` its decoder.
    """
    if len(dims) < 2:
        raise ValueError(f"an MLP needs at least input and output sizes, got dims={list(dims)}")
    layers: list[nn.Module] = []
    for i, (d_in, d_out) in enumerate(zip(dims[:-1], dims[1:])):
        layers.append(nn.Linear(d_in, d_out))
        last = i == len(dims) - 2
        if not last:
            layers.append(activation(hidden_activation))
        elif final_activation is not None:
            layers.append(activation(final_activation))
    return nn.Sequential(*layers)


def matmul_macs(module: nn.Module) -> int:
    """Multiply-adds per input row of every linear layer inside ``module`` (``nn.Linear`` and
    :class:`~lerobot_histat.tokenizers.lipschitz.LipschitzLinear`)."""
    from lerobot_histat.tokenizers.lipschitz import LipschitzLinear  # lipschitz.py imports this module

    return sum(m.in_features * m.out_features for m in module.modules()
               if isinstance(m, (nn.Linear, LipschitzLinear)))


def valid_weights(action_is_pad: Tensor | None, batch: int, seq: int, name: str) -> Tensor | None:
    """Per-row loss weights ``(B*S,)`` that average over the non-padded actions only, or ``None``
    when nothing is padded (then a plain mean is used)."""
    if action_is_pad is None:
        return None
    if action_is_pad.shape != (batch, seq):
        raise TokenizerInputError(
            f"{name}: action_is_pad must have shape {(batch, seq)} (batch, seq_len), "
            f"got {tuple(action_is_pad.shape)}"
        )
    valid = (~action_is_pad.bool()).reshape(-1).float()
    # clamp: an all-padded batch gives zero losses instead of NaN.
    return valid / valid.sum().clamp_min(1.0)


def reduce_rows(row_values: Tensor, weights: Tensor | None) -> Tensor:
    """Average a per-row quantity ``(N,)`` over the valid rows."""
    if weights is None:
        return row_values.mean()
    return (row_values * weights).sum()


def sq_norm_rows(x: Tensor) -> Tensor:
    """``||x_k||_2^2`` per row: the paper's losses (eqs. 5-8) are squared L2 norms per sample,
    averaged over the B*S samples."""
    return x.pow(2).sum(-1)


def chunk_positions(batch: int, seq: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    """Normalised position of each action in its chunk, ``i/(S-1)`` (0 for S == 1)."""
    pos = torch.arange(seq, device=device, dtype=dtype) / max(seq - 1, 1)
    return pos.expand(batch, seq)
