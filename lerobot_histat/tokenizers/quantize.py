"""Quantizer modules: nearest-code vector quantization and lookup-free quantization.

Each quantizer takes rows ``x`` ``(N, D)`` (plus optional per-row loss weights that exclude padded
actions) and returns a :class:`QuantizerOutput`: the straight-through quantized rows (value = code,
gradient -> ``x``), the raw code vectors (gradient -> codebook), the indices, its *unweighted* loss
terms, their weighted sum (each quantizer is built with its own loss weights) and cheap codebook-health
statistics. Both also offer the loss-free path a tokenizer's ``encode`` uses (:meth:`quantize`), the
code vectors of indices (:meth:`lookup`) and their cost per row for ``flops_per_action``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lerobot_histat.tokenizers.losses import LossPart, reduce_rows, sq_norm_rows

logger = logging.getLogger(__name__)

CODEBOOK_INITS = ("random", "batch")


@dataclass(kw_only=True)
class QuantizerOutput(LossPart):
    """A :class:`LossPart` (``losses``, weighted ``loss``, ``metrics``) plus the quantized rows."""

    quantized: Tensor  # (N, D) straight-through: forward value = code, backward gradient -> input
    codes: Tensor  # (N, D) the selected code vectors themselves (gradient -> codebook)
    indices: Tensor  # (N,) long

    @property
    def usage(self) -> Tensor | None:
        """Fraction of codes used by the (valid) rows of this batch (None without statistics)."""
        return self.metrics.get("usage")

    @property
    def perplexity(self) -> Tensor | None:
        """exp(entropy of the code histogram) (None without statistics)."""
        return self.metrics.get("perplexity")


def straight_through(x: Tensor, q: Tensor) -> Tensor:
    """``q`` in the forward pass, gradient straight to ``x``; just ``q`` when autograd is off."""
    return x + (q - x).detach() if torch.is_grad_enabled() else q


def code_statistics(indices: Tensor, n_codes: int, weights: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
    """Histogram share ``(K,)``, usage fraction and perplexity of a batch of code indices (bincount:
    no python loops, no device sync)."""
    counts = torch.bincount(indices, weights=weights, minlength=n_codes).float()
    share = counts / counts.sum().clamp_min(1e-12)
    usage = (share > 0).float().mean()
    entropy = -(share * torch.log(share.clamp_min(1e-12))).sum()
    return share, usage, entropy.exp()


class _QuantizeLosses(torch.autograd.Function):
    """Straight-through output and the two VQ losses of one level in a single pass.

    Returns ``(quantized, commit, codebook)``:

    - ``quantized`` has the value of ``q`` and passes its gradient to ``x`` unchanged
      (``x + sg(q - x)``, the straight-through estimator);
    - ``commit = mean_k w_k ||x_k - sg(q_k)||^2`` (gradient to ``x`` only);
    - ``codebook = mean_k w_k ||sg(x_k) - q_k||^2`` (gradient to ``q`` only).

    The two losses share one value and one difference tensor, so a level costs one pass over the
    ``(N, D)`` latents forward and one fused multiply-add per input backward, instead of the five
    passes the textbook ``detach()`` formulation makes -- with exactly the stop-gradients of eqs. 5-6.
    """

    @staticmethod
    def forward(ctx, x: Tensor, q: Tensor, weights: Tensor | None):
        diff = x - q
        rows = diff.pow(2).sum(-1)
        val = rows.mean() if weights is None else (rows * weights).sum()
        ctx.save_for_backward(diff, weights)
        ctx.has_weights = weights is not None
        return q.detach().clone(), val, val.clone()

    @staticmethod
    def backward(ctx, g_quantized: Tensor, g_commit: Tensor, g_codebook: Tensor):
        diff, weights = ctx.saved_tensors
        # Fold scalars (and per-row weights) first so each input gradient is one (N, D) pass.
        row = weights[:, None] * 2.0 if ctx.has_weights else 2.0 / diff.shape[0]
        gx = torch.addcmul(g_quantized, diff, row * g_commit) if ctx.needs_input_grad[0] else None
        gq = diff * (row * -g_codebook) if ctx.needs_input_grad[1] else None
        return gx, gq, None


def quantize_with_losses(x: Tensor, q: Tensor, weights: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
    """``(quantized_st, commit, codebook)``; see :class:`_QuantizeLosses`."""
    return _QuantizeLosses.apply(x, q, weights)


def commit_codebook_losses(x: Tensor, q: Tensor, weights: Tensor | None) -> tuple[Tensor, Tensor]:
    """Only the two losses of :func:`quantize_with_losses`."""
    _, commit, codebook = _QuantizeLosses.apply(x, q, weights)
    return commit, codebook


class VectorQuantizer(nn.Module):
    """Nearest-code (L2) vector quantization with a learned codebook (van den Oord et al. 2017).

    ``j* = argmin_j ||x - z_j||^2 = argmax_j (2 x z_j^T - ||z_j||^2)``, computed with one ``addmm``.

    Losses (HiST-AT eqs. 5-6): ``commit = mean_k ||x_k - sg(q_k)||^2`` (gradient into the input only)
    and ``codebook = mean_k ||sg(x_k) - q_k||^2`` (gradient into the codebook only). The returned
    ``quantized`` is ``x + sg(q - x)``, so gradients from downstream losses reach the input unchanged
    (straight-through estimator).

    Codebook health -- dead-code re-seeding (as HVQ): during training an exponential moving average of
    each code's usage share is kept (``ema_usage``, decay ``ema_decay``). Before quantizing a batch,
    every code whose EMA share fell below ``dead_code_threshold / K`` (i.e. that fraction of a uniform
    share) is replaced by a random valid row of that batch and its EMA reset to the uniform share.
    ``dead_code_threshold=0`` disables it. Initialisation: ``"random"`` (the paper: codebooks randomly
    initialised, ``U(-1/K, 1/K)`` as VQ-VAE) or ``"batch"`` (codes copied from random rows of the first
    training batch).

    Loss weights: ``loss = commit_weight * commit + codebook_weight * codebook`` (0.25 each: VQ-VAE's
    beta, HiST-AT's lambda_vq, LipVQ-VAE's weights).
    """

    def __init__(self, dim: int, n_codes: int, dead_code_threshold: float = 0.1, ema_decay: float = 0.8,
                 init: str = "random", commit_weight: float = 0.25, codebook_weight: float = 0.25):
        super().__init__()
        if init not in CODEBOOK_INITS:
            raise ValueError(f"unknown codebook init {init!r}; choose one of {CODEBOOK_INITS}")
        if n_codes < 2:
            raise ValueError(f"a codebook needs at least 2 codes, got n_codes={n_codes}")
        if not 0.0 <= ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {ema_decay}")
        self.dim, self.n_codes = dim, n_codes
        self.dead_code_threshold, self.ema_decay, self.init = dead_code_threshold, ema_decay, init
        self.commit_weight, self.codebook_weight = commit_weight, codebook_weight
        self.codebook = nn.Parameter(torch.empty(n_codes, dim).uniform_(-1.0 / n_codes, 1.0 / n_codes))
        # EMA usage share per code; a negative value marks "not yet started" (set on first batch).
        self.register_buffer("ema_usage", torch.full((n_codes,), -1.0))
        self.register_buffer("initialized", torch.tensor(init == "random"))

    # -- pieces, public so tokenizers can reuse them (e.g. on a codebook-sized input) ------------------
    def nearest(self, x: Tensor) -> Tensor:
        """Indices of the nearest codes (no gradient)."""
        with torch.no_grad():
            cb = self.codebook
            scores = torch.addmm(cb.pow(2).sum(1).neg().unsqueeze(0), x, cb.t(), alpha=2.0)
            return scores.max(1).indices  # faster than argmax(1) on CPU

    def lookup(self, indices: Tensor) -> Tensor:
        """Code vectors for indices (gradient -> codebook)."""
        return F.embedding(indices, self.codebook)

    def quantize(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``(quantized, indices)`` without losses, statistics or codebook maintenance (``encode``);
        straight-through when autograd is on."""
        indices = self.nearest(x)
        return straight_through(x, self.lookup(indices)), indices

    @property
    def search_macs(self) -> int:
        """Multiply-adds per row of the nearest-code search (no gradient flows through it)."""
        return self.dim * self.n_codes

    #: Multiply-adds per row of loss terms that are differentiated (none: the losses are elementwise).
    loss_macs: int = 0

    @torch.no_grad()
    def _sample_rows(self, x: Tensor, weights: Tensor | None, n: int) -> Tensor:
        probs = torch.ones(x.shape[0], device=x.device) if weights is None else weights
        return x[torch.multinomial(probs, n, replacement=True)]

    @torch.no_grad()
    def _maintain(self, x: Tensor, weights: Tensor | None) -> None:
        """Batch initialisation and dead-code re-seeding (training only), before quantizing."""
        if not bool(self.initialized):
            self.codebook.copy_(self._sample_rows(x, weights, self.n_codes))
            self.initialized.fill_(True)
            self._sync_from_rank0()
            return
        if self.dead_code_threshold > 0 and bool(self.ema_usage[0] >= 0):
            dead = self.ema_usage < self.dead_code_threshold / self.n_codes
            self.codebook.copy_(torch.where(dead[:, None], self._sample_rows(x, weights, self.n_codes),
                                            self.codebook))
            self.ema_usage.copy_(torch.where(dead, torch.full_like(self.ema_usage, 1.0 / self.n_codes),
                                             self.ema_usage))
            self._sync_from_rank0()

    @torch.no_grad()
    def _sync_from_rank0(self) -> None:
        """In multi-process training each rank re-seeds from its own batch; gradient all-reduce never
        undoes an in-place edit, so the codebooks would drift apart. Rank 0's codebook and usage win.
        Every rank reaches this call at the same steps (the branch conditions depend only on state that
        is identical across ranks), so the collectives match."""
        if torch.distributed.is_available() and torch.distributed.is_initialized() \
                and torch.distributed.get_world_size() > 1:
            torch.distributed.broadcast(self.codebook.data, src=0)
            torch.distributed.broadcast(self.ema_usage, src=0)

    def forward(self, x: Tensor, weights: Tensor | None = None, with_stats: bool = True) -> QuantizerOutput:
        """Quantize rows ``x`` ``(N, dim)``; ``weights`` ``(N,)`` (from ``valid_weights``) average the
        losses over non-padded rows and keep padded rows out of the statistics and re-seeding."""
        if self.training:
            self._maintain(x, weights)
        indices = self.nearest(x)
        codes = self.lookup(indices)
        quantized, commit, codebook = quantize_with_losses(x, codes, weights)
        metrics: dict[str, Tensor] = {}
        if self.training or with_stats:
            share, metrics["usage"], metrics["perplexity"] = code_statistics(indices, self.n_codes, weights)
            if self.training:
                with torch.no_grad():
                    started = self.ema_usage >= 0
                    ema = self.ema_decay * self.ema_usage + (1 - self.ema_decay) * share
                    self.ema_usage.copy_(torch.where(started, ema, torch.full_like(ema, 1.0 / self.n_codes)))
        return QuantizerOutput(losses={"commit": commit, "codebook": codebook},
                               loss=self.commit_weight * commit + self.codebook_weight * codebook,
                               metrics=metrics, quantized=quantized, codes=codes, indices=indices)


class LookupFreeQuantizer(nn.Module):
    """Lookup-free quantization (Yu et al. 2024, MAGVIT-v2).

    Each of the ``n_bits`` latent dimensions is quantized to its sign (``+1``/``-1``), so the implicit
    codebook is the ``2^n_bits`` corners of the hypercube and no code vector is learned. The index is
    ``sum_i [q_i > 0] 2^i``.

    Losses: ``commit = mean ||x - sg(q)||^2``; the entropy term ``entropy = per_sample_entropy -
    diversity_weight * codebook_entropy``, with ``p(c | x) = softmax(-||x - c||^2 / temperature)`` over
    all ``2^n_bits`` codes: minimising the per-sample entropy makes each latent confident, maximising
    the entropy of the batch-averaged distribution spreads the batch over the codebook. The entropy
    term is only computed when it can train something (autograd on, or training mode).
    ``loss = commit_weight * commit + entropy_weight * entropy`` (0.25 and 0.1, as MAGVIT-v2 /
    vector-quantize-pytorch). Straight-through gradients as :class:`VectorQuantizer`; there is no
    codebook loss (nothing to learn).
    """

    def __init__(self, n_bits: int = 10, temperature: float = 0.01, diversity_weight: float = 1.0,
                 commit_weight: float = 0.25, entropy_weight: float = 0.1):
        super().__init__()
        if not 1 <= n_bits <= 16:
            raise ValueError(f"n_bits must be in [1, 16] (the entropy term enumerates 2^n_bits codes), "
                             f"got {n_bits}")
        self.n_bits, self.n_codes = n_bits, 2 ** n_bits
        self.temperature, self.diversity_weight = temperature, diversity_weight
        self.commit_weight, self.entropy_weight = commit_weight, entropy_weight
        self.register_buffer("bit_values", 2 ** torch.arange(n_bits), persistent=False)
        all_codes = ((torch.arange(self.n_codes)[:, None] & self.bit_values) > 0).float() * 2 - 1
        self.register_buffer("all_codes", all_codes, persistent=False)  # (2^d, d)

    def indices_to_codes(self, indices: Tensor) -> Tensor:
        """``(...)`` long -> ``(..., n_bits)`` of +-1."""
        return ((indices[..., None] & self.bit_values) > 0).to(torch.float32) * 2 - 1

    def lookup(self, indices: Tensor) -> Tensor:
        """Code vectors (+-1) of indices, in the module's float dtype."""
        return F.embedding(indices, self.all_codes)

    def _signs(self, x: Tensor) -> tuple[Tensor, Tensor]:
        codes = torch.where(x > 0, 1.0, -1.0).to(x.dtype)
        return codes, ((codes > 0).long() * self.bit_values).sum(-1)

    def quantize(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``(quantized, indices)`` without losses or statistics (``encode``)."""
        codes, indices = self._signs(x)
        return straight_through(x, codes), indices

    #: The sign needs no search.
    search_macs: int = 0

    @property
    def loss_macs(self) -> int:
        """Multiply-adds per row of the entropy logits ``x @ all_codes^T``, which are differentiated."""
        return self.n_bits * self.n_codes

    def forward(self, x: Tensor, weights: Tensor | None = None, with_stats: bool = True) -> QuantizerOutput:
        codes, indices = self._signs(x)
        quantized = x + (codes - x).detach()
        commit = reduce_rows(sq_norm_rows(x - codes), weights)  # codes carry no gradient already
        losses = {"commit": commit}
        loss = self.commit_weight * commit
        metrics: dict[str, Tensor] = {}
        if torch.is_grad_enabled() or self.training:
            # ||x - c||^2 = ||x||^2 - 2 x.c + d: the row constant drops out of the softmax.
            logits = (2.0 / self.temperature) * (x @ self.all_codes.t())
            log_p = logits.log_softmax(-1)
            p = log_p.exp()
            per_sample = reduce_rows(-(p * log_p).sum(-1), weights)
            avg_p = p.mean(0) if weights is None else (p * weights[:, None]).sum(0)
            codebook_entropy = -(avg_p * torch.log(avg_p.clamp_min(1e-12))).sum()
            losses["entropy"] = per_sample - self.diversity_weight * codebook_entropy
            loss = loss + self.entropy_weight * losses["entropy"]
            metrics.update(per_sample_entropy=per_sample.detach(), codebook_entropy=codebook_entropy.detach())
        if self.training or with_stats:
            _, metrics["usage"], metrics["perplexity"] = code_statistics(indices, self.n_codes, weights)
        return QuantizerOutput(losses=losses, loss=loss, metrics=metrics, quantized=quantized, codes=codes,
                               indices=indices)
