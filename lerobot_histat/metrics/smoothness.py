"""Least-energy smoothness of a latent trajectory (after Horn 1983, "The curve of least energy").

Horn's energy of a curve is the integral of its squared curvature, ``E = \\int kappa(s)^2 ds``; the
smoothest curve between two points (a straight line) has ``E = 0``. For a discrete trajectory of
latent vectors ``z_1 .. z_N`` (one per control step) we use the second-difference form

    S = sum_t ||z_{t+1} - 2 z_t + z_{t-1}||^2  /  sum_t ||z_{t+1} - z_t||^2

(numerator over t = 2..N-1, denominator over t = 1..N-1, both summed over all episode segments).

Why this form:

- For a curve sampled at constant speed with step ``h``, ``z_{t+1} - 2 z_t + z_{t-1} ~ kappa h^2 n``
  and ``||z_{t+1} - z_t|| ~ h``, so ``S ~ mean_t (kappa_t h)^2 = mean_t theta_t^2``: the mean squared
  turning angle per step, i.e. Horn's discrete energy ``sum theta_t^2 / h`` per unit of arc length,
  made dimensionless. Unlike the turning-angle form it stays defined when consecutive latents are
  equal (a VQ tokenizer emits the same code for several steps), where turning angles are not.
- It is invariant to scaling (``z -> a z``), translation and rotation of the latent space, so
  tokenizers with latents of different magnitude and dimension compare fairly.
- It also charges changes of *speed* (tangential acceleration), which is what jitter in a
  control-rate latent sequence is.
- It is bounded: ``0 <= S <= 4``. A straight line at constant speed scores 0; i.i.d. noise scores
  about 3; a piecewise-constant sequence with isolated jumps about 2; an alternating sequence 4.

Lower is smoother. A constant trajectory (no motion at all) scores 0 by convention.
"""

from __future__ import annotations

import logging

import torch
from torch import Tensor

logger = logging.getLogger(__name__)


def _segments(n: int, episode_index: Tensor | None) -> list[tuple[int, int]]:
    """``[start, end)`` ranges of consecutive rows that share an episode index."""
    if episode_index is None:
        return [(0, n)]
    if episode_index.shape != (n,):
        raise ValueError(f"episode_index must have shape ({n},), one entry per row, got "
                         f"{tuple(episode_index.shape)}")
    change = torch.nonzero(episode_index[1:] != episode_index[:-1]).flatten() + 1
    bounds = [0, *change.tolist(), n]
    return list(zip(bounds[:-1], bounds[1:]))


def _energy_terms(z: Tensor) -> tuple[float, float]:
    if z.shape[0] < 3:
        return 0.0, 0.0
    d1 = z[1:] - z[:-1]
    d2 = d1[1:] - d1[:-1]
    return float(d2.pow(2).sum()), float(d1.pow(2).sum())


def least_energy_smoothness(latents: Tensor, episode_index: Tensor | None = None) -> float:
    """Smoothness score ``S`` (module docstring) of a latent trajectory ``(N, D)``; lower is smoother.

    ``episode_index`` ``(N,)`` splits the rows into episodes so differences never bridge two
    episodes (segments shorter than 3 rows contribute nothing).
    """
    if not isinstance(latents, Tensor) or latents.ndim != 2:
        shape = tuple(latents.shape) if isinstance(latents, Tensor) else type(latents).__name__
        raise ValueError(f"latents must be a (N, D) tensor, one latent per time step, got {shape}; "
                         "flatten (B, S, D) embeddings of consecutive steps with .reshape(-1, D)")
    if latents.shape[0] < 3:
        raise ValueError(f"a smoothness score needs at least 3 consecutive latents, got {latents.shape[0]}")
    z = latents.detach().double()
    if not torch.isfinite(z).all():
        raise ValueError("latents contain NaN or inf")
    num = den = 0.0
    for start, end in _segments(z.shape[0], episode_index):
        a, b = _energy_terms(z[start:end])
        num, den = num + a, den + b
    return 0.0 if den == 0.0 else num / den


@torch.no_grad()
def tokenizer_smoothness(tokenizer, actions: Tensor, episode_index: Tensor | None = None, n: int = 500,
                         timestamps: Tensor | None = None) -> float:
    """Encode the first ``n`` of ``actions`` ``(N, action_dim)`` (consecutive steps of episodes, in
    order) with ``tokenizer.encode`` and score the trajectory of their embeddings with
    :func:`least_energy_smoothness`, one segment per episode.

    Each episode segment is encoded as one sequence ``(1, L, action_dim)`` so chunk-based tokenizers
    see whole runs of the episode; ``timestamps`` ``(N,)`` (normalised episode time) are passed along
    when given. Segments shorter than the tokenizer's ``min_seq_len`` are skipped.
    """
    if actions.ndim != 2:
        raise ValueError(f"actions must be (N, action_dim) consecutive steps, got {tuple(actions.shape)}")
    actions = actions[:n]
    episode_index = None if episode_index is None else episode_index[:n]
    timestamps = None if timestamps is None else timestamps[:n]
    was_training = tokenizer.training
    tokenizer.eval()
    try:
        pieces, ep_ids = [], []
        for k, (start, end) in enumerate(_segments(actions.shape[0], episode_index)):
            if end - start < max(3, getattr(tokenizer, "min_seq_len", 1)):
                continue
            ts = None if timestamps is None else timestamps[None, start:end]
            emb = tokenizer.encode(actions[None, start:end], ts)[0]
            pieces.append(emb.reshape(end - start, -1))
            ep_ids.append(torch.full((end - start,), k))
        if not pieces:
            raise ValueError("no episode segment is long enough to score; pass more consecutive actions")
        return least_energy_smoothness(torch.cat(pieces), torch.cat(ep_ids))
    finally:
        tokenizer.train(was_training)
