r"""Least-energy smoothness of a latent trajectory (after Horn 1983, "The curve of least energy").

The paper scores a tokenizer by "the energy required to traverse" the trajectory of its latents over
N = 500 consecutive actions (lower = smoother) and gives no formula; this is ours. Think of a unit
point mass that must visit latent ``z_t`` at control step ``t``. Between steps it moves with velocity
``z_{t+1} - z_t``; at step ``t`` it must be pushed with the impulse ``z_{t+1} - 2 z_t + z_{t-1}``. The
energy spent pushing it, ``sum_t ||z_{t+1} - 2 z_t + z_{t-1}||^2``, is the discrete bending energy
``\int ||z''||^2 dt`` that a cubic spline minimises; along a path traversed at constant speed ``v``,
``||z''|| = kappa v^2``, so it is Horn's ``\int kappa^2 ds`` up to the speed. A straight path at
constant speed needs none. To compare tokenizers whose latents have different scales, the energy is
measured in units of the trajectory's own spread::

    S = sum_e sum_{t=2}^{N_e - 1} ||z_{t+1} - 2 z_t + z_{t-1}||^2
        / sum_e sum_{t=1}^{N_e} ||z_t - mean_e(z)||^2

with both sums running over the episodes ``e`` separately (never across an episode boundary) and the
mean taken per episode.

Properties:

- ``S = 0`` exactly for a straight, constant-speed path (and, by convention, for a constant one).
- Scale, translation and rotation invariant (``z -> a Q z + b``): both sums are quadratic in the
  centred latents. Dimension invariant in the sense that matters for comparing tokenizers: a ratio of
  squared norms does not change when the path is embedded isometrically in more dimensions (extra
  constant or zero dimensions, an orthonormal map into a larger space) or when dimensions are
  repeated (``z -> [z, z]``); it is the spread-weighted average of the per-dimension scores, so the
  latent width alone neither helps nor hurts.
- Jerkiness raises it: i.i.d. noise scores about 6 (``E||d2 z||^2 = 6 sigma^2`` per dimension); a
  circle sampled with step angle ``theta`` scores ``(2 (1 - cos theta))^2 ~ theta^4``.
- It counts how often a quantised path jumps: a path that switches between two codes, spending equal
  time on each, with jumps at least two steps apart, scores ``8 J / N`` for ``J`` jumps in ``N``
  steps (2 jumps in 500 steps: 0.03; a jump every other step: 4). The previous form
  ``sum ||d2 z||^2 / sum ||d z||^2`` scored about 2 for *every* piecewise-constant path, however
  rarely it jumped, and could never exceed 4.
- Bounded: ``0 <= S <= 16`` (the second-difference operator has norm at most 4); the maximum is a
  path alternating between two points at every step.

Lower is smoother.

:func:`lipvq_smoothness` is the other form, the one of LipVQ-VAE's public ``smoothness.py`` (the prior
work the paper builds on, whose table the paper's Table IX extends): the plain energy
``sum_e sum_t ||z_{t+1} - 2 z_t + z_{t-1}||^2``, not normalised. It grows with the latents' scale and with
``N``, and a latent collapsed to one code scores 0, so compare it only between tokenizers scored on the
same actions, and read it next to :func:`least_energy_smoothness` and the number of distinct latents.
"""

from __future__ import annotations

import logging

import torch
from torch import Tensor

from lerobot_histat.datasets.episode_progress import progress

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
    """``(sum ||d2 z||^2, sum ||z - mean z||^2)`` of one episode segment ``(n, D)``."""
    if z.shape[0] < 3:
        return 0.0, 0.0
    d2 = z[2:] - 2 * z[1:-1] + z[:-2]
    return float(d2.pow(2).sum()), float((z - z.mean(0)).pow(2).sum())


def least_energy_smoothness(latents: Tensor, episode_index: Tensor | None = None) -> float:
    """Smoothness score ``S`` (module docstring) of a latent trajectory ``(N, D)``; lower is smoother.

    ``episode_index`` ``(N,)`` splits the rows into episodes so differences never bridge two
    episodes (segments shorter than 3 rows contribute nothing).
    """
    z = _checked(latents)
    energy = spread = 0.0
    for start, end in _segments(z.shape[0], episode_index):
        e, v = _energy_terms(z[start:end])
        energy, spread = energy + e, spread + v
    return 0.0 if spread == 0.0 else energy / spread


def lipvq_smoothness(latents: Tensor, episode_index: Tensor | None = None) -> float:
    """LipVQ-VAE's smoothness (module docstring): ``sum ||z_{t+1} - 2 z_t + z_{t-1}||^2`` over the
    trajectory ``(N, D)``, per episode segment, unnormalised; lower is smoother."""
    z = _checked(latents)
    return float(sum(_energy_terms(z[a:b])[0] for a, b in _segments(z.shape[0], episode_index)))


def _checked(latents: Tensor) -> Tensor:
    if not isinstance(latents, Tensor) or latents.ndim != 2:
        shape = tuple(latents.shape) if isinstance(latents, Tensor) else type(latents).__name__
        raise ValueError(f"latents must be a (N, D) tensor, one latent per time step, got {shape}; "
                         "flatten (B, S, D) embeddings of consecutive steps with .reshape(-1, D)")
    if latents.shape[0] < 3:
        raise ValueError(f"a smoothness score needs at least 3 consecutive latents, got {latents.shape[0]}")
    z = latents.detach().double()
    if not torch.isfinite(z).all():
        raise ValueError("latents contain NaN or inf")
    return z


@torch.no_grad()
def tokenizer_latents(tokenizer, actions: Tensor, episode_index: Tensor | None = None, n: int = 500,
                      timestamps: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Embeddings ``(M, embedding_dim)`` of the first ``n`` of ``actions`` ``(N, action_dim)``
    (consecutive steps of episodes, in order) and their episode segment ids ``(M,)``.

    Each episode segment is encoded as one sequence ``(1, L, action_dim)`` with ``tokenizer.encode``
    (in eval mode, restored after) so chunk-based tokenizers see whole runs of the episode;
    ``timestamps`` ``(N,)`` (normalised episode time) are passed along when given. Segments shorter
    than the tokenizer's ``min_seq_len`` (or than 3 steps) are skipped.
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
        return torch.cat(pieces), torch.cat(ep_ids)
    finally:
        tokenizer.train(was_training)


def tokenizer_smoothness(tokenizer, actions: Tensor, episode_index: Tensor | None = None, n: int = 500,
                         timestamps: Tensor | None = None) -> float:
    """:func:`least_energy_smoothness` of the embeddings :func:`tokenizer_latents` returns: the first
    ``n`` actions, one segment per episode (never bridged)."""
    return least_energy_smoothness(*tokenizer_latents(tokenizer, actions, episode_index, n, timestamps))


def normalised_dataset_actions(root, repo_id: str) -> dict:
    """All actions of a LeRobotDataset, normalised with its mean/std (as the policies' pre-processors do),
    in dataset order, with ``episode_index``, ``frame_index`` and each row's episode length."""
    from pathlib import Path

    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"no LeRobotDataset at {root} (meta/info.json missing); pass the root and "
                                "repo id of a recorded dataset (lerobot-histat-record writes one)")
    ds = LeRobotDataset(repo_id, root=root)
    cols = ds.hf_dataset.with_format("numpy")
    actions = np.stack(cols["action"]).astype(np.float32)
    ep = np.asarray(cols["episode_index"], dtype=np.int64)
    frame = np.asarray(cols["frame_index"], dtype=np.int64)
    stats = ds.meta.stats["action"]
    mean, std = np.asarray(stats["mean"], np.float32), np.asarray(stats["std"], np.float32)
    std = np.where(std < 1e-8, 1.0, std)  # a constant dimension stays 0 instead of dividing by zero
    _, inverse, counts = np.unique(ep, return_inverse=True, return_counts=True)
    return {"actions": (actions - mean) / std, "episode_index": ep, "frame_index": frame,
            "episode_length": counts[inverse], "fps": ds.fps, "n_episodes": int(len(counts))}


def score_tokenizer(tokenizer, data: dict, n: int = 500) -> dict:
    """Both smoothness forms of the embeddings of the first ``n`` actions of ``data``
    (:func:`normalised_dataset_actions`), and how many distinct embeddings there are (a tokenizer that
    maps everything to one code scores 0 in both forms: the count says when that happened)."""
    ts = torch.from_numpy(progress(data["frame_index"], data["episode_length"]))
    z, seg = tokenizer_latents(tokenizer, torch.from_numpy(data["actions"]),
                               torch.from_numpy(data["episode_index"]), n=n, timestamps=ts)
    return {"least_energy": least_energy_smoothness(z, seg), "lipvq": lipvq_smoothness(z, seg),
            "distinct_latents": int(torch.unique(z, dim=0).shape[0]), "n_latents": int(z.shape[0])}
