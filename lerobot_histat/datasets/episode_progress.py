"""Episode progress: where a frame lies in its episode, ``frame_index / (episode_length - 1)`` in [0, 1].

It is what HiST-AT's temporal decoder reconstructs (the paper's timestamps). One definition for every place
that needs it: the ``icrt_histat`` pre-processor (the actions of a query window), ``act_histat`` (its history
actions), the prompt bank (a prompt's frames) and the smoothness metric.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor

__all__ = ["EpisodeTable", "progress"]


def progress(frame, length):
    """``frame / (length - 1)`` with ``frame`` clamped to the episode (``[0, length - 1]``); a one-frame episode
    is at 0. Tensors give float32 tensors, anything else a float32 numpy array."""
    if isinstance(frame, Tensor) or isinstance(length, Tensor):
        frame = torch.as_tensor(frame)
        length = torch.as_tensor(length, device=frame.device)
        last = (length - 1).clamp(min=0)
        return torch.minimum(frame.clamp(min=0), last).float() / last.clamp(min=1).float()
    frame, length = np.asarray(frame), np.asarray(length)
    last = np.maximum(length - 1, 0)
    # float32 division, as the torch branch does (a float64 one rounds differently in the last bit)
    return np.minimum(np.maximum(frame, 0), last).astype(np.float32) / np.maximum(last, 1).astype(np.float32)


class EpisodeTable:
    """First global ``index`` and length of every episode of a LeRobotDataset, to turn a batch's
    ``(episode_index, index)`` (LeRobot keeps both in every training sample) into progress."""

    def __init__(self, starts: Mapping[int, int], lengths: Mapping[int, int]):
        if set(starts) != set(lengths) or not starts:
            raise ValueError("EpisodeTable needs the start and the length of the same, non-empty set of episodes")
        n = max(starts) + 1
        self.starts = torch.full((n,), -1, dtype=torch.long)
        self.lengths = torch.zeros(n, dtype=torch.long)
        self.starts[list(starts)] = torch.tensor(list(starts.values()), dtype=torch.long)
        self.lengths[list(lengths)] = torch.tensor([lengths[e] for e in starts], dtype=torch.long)

    @classmethod
    def from_meta(cls, meta) -> EpisodeTable:
        """From a ``LeRobotDatasetMetadata`` (its ``episodes`` table: ``dataset_from_index``, ``length``)."""
        eps = meta.episodes.with_format("numpy")
        index = [int(e) for e in eps["episode_index"]]
        return cls(dict(zip(index, map(int, eps["dataset_from_index"]))), dict(zip(index, map(int, eps["length"]))))

    def knows(self, episode_index: Tensor) -> bool:
        ep = torch.as_tensor(episode_index).long().reshape(-1).cpu()
        return bool(ep.numel()) and int(ep.min()) >= 0 and int(ep.max()) < len(self.lengths) \
            and bool((self.starts[ep] >= 0).all())

    def window_progress(self, episode_index: Tensor, index: Tensor, offsets: Tensor) -> Tensor:
        """Progress ``(B, K)`` of the frames ``index + offsets`` (``offsets (K,)``: a window's frame offsets, e.g.
        a policy's ``action_delta_indices``; frames before the start or after the end are clamped to it, as
        LeRobot pads them)."""
        ep = torch.as_tensor(episode_index).long().reshape(-1).cpu()
        if not self.knows(ep):
            raise KeyError(f"episode(s) {sorted(set(ep.tolist()))} not in this table of {len(self.lengths)} "
                           "episodes: the batch comes from another dataset than the one the table was built from")
        frame = torch.as_tensor(index).long().reshape(-1).cpu() - self.starts[ep]
        offsets = torch.as_tensor(offsets, dtype=torch.long)
        return progress(frame[:, None] + offsets[None], self.lengths[ep][:, None])
