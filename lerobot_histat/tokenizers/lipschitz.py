"""Lipschitz-bounded linear layers and networks (HiST-AT eq. 2; Liu et al. 2022).

A linear map ``x -> W x + b`` is Lipschitz in the infinity norm with constant
``||W||_inf = max_i sum_j |W_ij|`` (the largest absolute row sum). Rescaling the rows bounds that
constant by a trainable ``softplus(c)``:

- ``mode="paper"`` (HiST-AT eq. 2): ``W_i <- W_i / sum_j |W_ij| * softplus(c)``. Every row then has
  absolute sum exactly ``softplus(c)``, so the bound is attained by the layer itself.
- ``mode="liu"`` (Liu et al. 2022, and LipVQ-VAE's code): ``W_i <- W_i * min(1, softplus(c) / sum_j
  |W_ij|)``; rows already inside the bound are left alone.

One ``c`` per layer, as the paper writes. It is initialised so that ``softplus(c)`` equals the largest
absolute row sum of the initial weight (Liu et al.'s initialisation; we invert the softplus so the
bound starts *exactly* there). LipVQ-VAE's public code starts ``c = 1`` against row sums near 100,
which scales the latents almost to a constant; we avoid that.

A :class:`LipschitzMLP` chains such layers with 1-Lipschitz activations (ReLU, tanh, leaky ReLU;
sigmoid is 1/4-Lipschitz), so the whole network is Lipschitz with constant at most the product of
the layer bounds: :meth:`LipschitzMLP.lipschitz_bound` is that product, the paper's
``L_reg`` regulariser, which :meth:`LipschitzMLP.regulariser` returns weighted by the network's own
``reg_weight`` (the paper's lambda_reg). GELU is *not* 1-Lipschitz (its slope peaks near 1.13) and is
refused.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lerobot_histat.tokenizers.layers import activation
from lerobot_histat.tokenizers.losses import LossPart

# Activations whose Lipschitz constant is <= 1, so the product of layer bounds stays a valid bound.
ONE_LIPSCHITZ = ("relu", "tanh", "leaky_relu", "sigmoid")
LIPSCHITZ_MODES = ("paper", "liu")


def inverse_softplus(y: float) -> float:
    """``c`` with ``softplus(c) == y`` (y > 0); numerically safe for large y."""
    if y <= 0:
        raise ValueError(f"softplus only takes positive values, got {y}")
    return y + math.log(-math.expm1(-y))


class LipschitzLinear(nn.Module):
    """``nn.Linear`` whose infinity-norm Lipschitz constant is bounded by ``softplus(c)``.

    Args:
        in_features, out_features, bias: as ``nn.Linear``.
        mode: ``"paper"`` (divide rows by their absolute sum, times softplus(c); eq. 2) or ``"liu"``
            (``min(1, softplus(c)/row_sum)``).
        c_init: initial bound ``softplus(c)``; ``None`` -> the largest absolute row sum of the initial
            weight (Liu et al.).
    """

    def __init__(self, in_features: int, out_features: int, bias: bool = True, mode: str = "paper",
                 c_init: float | None = None):
        super().__init__()
        if mode not in LIPSCHITZ_MODES:
            raise ValueError(f"unknown Lipschitz mode {mode!r}; choose one of {LIPSCHITZ_MODES}")
        self.in_features, self.out_features, self.mode = in_features, out_features, mode
        # Same initialisation as nn.Linear, so a Lipschitz encoder starts like a plain one.
        ref = nn.Linear(in_features, out_features, bias=bias)
        self.weight = nn.Parameter(ref.weight.detach().clone())
        self.bias = nn.Parameter(ref.bias.detach().clone()) if bias else None
        bound0 = float(self.weight.detach().abs().sum(1).max()) if c_init is None else float(c_init)
        self.c = nn.Parameter(torch.tensor(inverse_softplus(bound0)))

    def lipschitz_bound(self) -> Tensor:
        """``softplus(c)``: the layer's infinity-norm Lipschitz bound (differentiable)."""
        return F.softplus(self.c)

    def normalized_weight(self) -> Tensor:
        """The row-rescaled weight actually applied (compute once per pass and reuse)."""
        row_sum = self.weight.abs().sum(1, keepdim=True).clamp_min(1e-12)
        bound = self.lipschitz_bound()
        if self.mode == "paper":
            scale = bound / row_sum
        else:
            scale = torch.clamp(bound / row_sum, max=1.0)
        return self.weight * scale

    def forward(self, x: Tensor, weight: Tensor | None = None) -> Tensor:
        return F.linear(x, self.normalized_weight() if weight is None else weight, self.bias)

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, out_features={self.out_features}, mode={self.mode}"


class LipschitzMLP(nn.Module):
    """A stack of :class:`LipschitzLinear` layers with 1-Lipschitz activations between them.

    ``dims=[128, 208]`` with ``final_activation="sigmoid"`` is HiST-AT's / LipVQ-VAE's ``f_psi``.

    Args:
        dims: layer sizes ``[d_in, d_1, ..., d_out]``.
        hidden_activation: activation between layers (must be 1-Lipschitz: relu, tanh, leaky_relu).
        final_activation: optional activation after the last layer (sigmoid/tanh/relu or None).
        mode, c_init: passed to every :class:`LipschitzLinear`.
        reg_weight: weight of the bound in :meth:`regulariser` (the paper's lambda_reg).
    """

    def __init__(self, dims: Sequence[int], hidden_activation: str = "relu",
                 final_activation: str | None = None, mode: str = "paper", c_init: float | None = None,
                 reg_weight: float = 0.0):
        super().__init__()
        if len(dims) < 2:
            raise ValueError(f"a Lipschitz network needs at least input and output sizes, got {list(dims)}")
        for name in (hidden_activation, final_activation):
            if name is not None and name not in ONE_LIPSCHITZ:
                raise ValueError(
                    f"activation {name!r} is not 1-Lipschitz, so the product of layer bounds would not "
                    f"bound the network; use one of {ONE_LIPSCHITZ}"
                )
        self.layers = nn.ModuleList(
            LipschitzLinear(a, b, mode=mode, c_init=c_init) for a, b in zip(dims[:-1], dims[1:])
        )
        self.hidden_activation = activation(hidden_activation)
        self.final_activation = activation(final_activation)
        self.in_features, self.out_features = dims[0], dims[-1]
        self.reg_weight = reg_weight

    def normalized_weights(self) -> list[Tensor]:
        return [layer.normalized_weight() for layer in self.layers]

    def forward(self, x: Tensor, weights: Sequence[Tensor] | None = None) -> Tensor:
        """Apply the network; pass ``weights`` from :meth:`normalized_weights` to reuse them when the
        network is applied several times in one pass."""
        weights = self.normalized_weights() if weights is None else weights
        last = len(self.layers) - 1
        for i, (layer, w) in enumerate(zip(self.layers, weights)):
            x = layer(x, w)
            act = self.hidden_activation if i < last else self.final_activation
            if not torch.is_grad_enabled() and isinstance(act, (nn.Sigmoid, nn.ReLU, nn.Tanh)):
                # inference: activate in place, saving one (N, D) allocation and pass
                x = {nn.Sigmoid: torch.sigmoid_, nn.ReLU: torch.relu_, nn.Tanh: torch.tanh_}[type(act)](x)
            else:
                x = act(x)
        return x

    def lipschitz_bound(self) -> Tensor:
        """Product of the layers' ``softplus(c)``: the network's Lipschitz bound and the paper's
        ``L_reg`` term (differentiable)."""
        bound = self.layers[0].lipschitz_bound()
        for layer in self.layers[1:]:
            bound = bound * layer.lipschitz_bound()
        return bound

    def regulariser(self) -> LossPart:
        """``L_reg``: the bound as loss term ``reg`` (weighted by ``reg_weight``), and as metric
        ``lipschitz``."""
        bound = self.lipschitz_bound()
        return LossPart.single("reg", bound, self.reg_weight, {"lipschitz": bound})
