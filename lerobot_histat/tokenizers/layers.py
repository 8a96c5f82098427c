"""Shared building blocks of the learned tokenizers: activations, plain MLP builders and chunk positions
(loss bookkeeping is in :mod:`~lerobot_histat.tokenizers.losses`, FLOP counting in
:mod:`~lerobot_histat.tokenizers.autoencoder`).

Kept separate from the tokenizers so HiST-AT and its baselines (VQ-VAE, LipVQ-VAE, LFQ-VAE) use the
very same encoder/decoder shapes. It imports no other tokenizer module, so any of them may import it.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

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


def chunk_positions(batch: int, seq: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    """Normalised position of each action in its chunk, ``i/(S-1)`` (0 for S == 1)."""
    pos = torch.arange(seq, device=device, dtype=dtype) / max(seq - 1, 1)
    return pos.expand(batch, seq)
