"""Loss bookkeeping shared by the learned tokenizers: padding-aware row averages, and how the loss
terms of a tokenizer's parts (quantizers, Lipschitz regularisers, decoders) are collected.

Each part that contributes to the loss returns a :class:`LossPart`: its *unweighted* terms (what the
policy logs), their weighted sum under the weights the part was built with, and logging metrics.
A tokenizer adds its parts to a :class:`LossBook`, optionally with a name suffix per level
(``commit`` -> ``commit_z``), and the book gives the ``losses``/``loss``/``metrics`` of
:class:`~lerobot_histat.tokenizers.base.TokenizerOutput`. So every weight lives in exactly one place:
the module that computes the term.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from lerobot_histat.tokenizers.base import TokenizerInputError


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


@dataclass
class LossPart:
    """What one part of a tokenizer adds to the loss.

    ``losses``: named unweighted terms; ``loss``: their weighted sum (the part owns its weights);
    ``metrics``: scalars for logging (tensors are fine, the book converts them to floats).
    """

    losses: dict[str, Tensor] = field(default_factory=dict)
    loss: Tensor | None = None
    metrics: dict[str, Tensor | float] = field(default_factory=dict)

    @classmethod
    def single(cls, name: str, value: Tensor, weight: float, metrics: dict | None = None) -> LossPart:
        """One term ``name`` with weight ``weight``."""
        return cls({name: value}, weight * value, dict(metrics or {}))


class LossBook:
    """Collects the :class:`LossPart` s of one forward pass."""

    def __init__(self) -> None:
        self.losses: dict[str, Tensor] = {}
        self._metrics: dict[str, Tensor | float] = {}
        self._total: Tensor | None = None

    def add(self, part: LossPart, suffix: str = "") -> None:
        """Add a part's terms and metrics (names get ``suffix``) and its weighted loss."""
        self.losses.update({k + suffix: v for k, v in part.losses.items()})
        self._metrics.update({k + suffix: v for k, v in part.metrics.items()})
        if part.loss is not None:
            self._total = part.loss if self._total is None else self._total + part.loss

    def metric(self, name: str, value: Tensor | float) -> None:
        self._metrics[name] = value

    @property
    def total(self) -> Tensor:
        if self._total is None:
            raise RuntimeError("LossBook.total: no part with a loss was added")
        return self._total

    def metrics(self) -> dict[str, float]:
        """All metrics as python floats (one host sync each, after the pass)."""
        with torch.no_grad():
            return {k: float(v) for k, v in self._metrics.items()}
