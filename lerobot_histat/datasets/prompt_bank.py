"""Prompt demonstrations for in-context training and inference, drawn from a LeRobotDataset.

ICRT conditions the policy on a full demonstration of the task. ``lerobot-train`` hands the policy
windows of ONE episode, so the policy asks this bank for a prompt: per query sample, a DIFFERENT episode
with the same ``task_index``.

Memory: state, environment-state and action columns of the whole dataset are held in memory as
float32 arrays (``n_frames * (state + env + action dims) * 4`` bytes; 1M frames of 7+9+7 dims ~ 92 MB).
Images are decoded on demand, only for the (at most ``max_prompt_steps``) frames a prompt uses, and with
``cache_images=True`` kept per episode: ``n_episodes * max_prompt_steps * C*H*W * 4`` bytes per camera
(e.g. 100 episodes x 48 steps x 3x64x64 -> 236 MB). Turn the cache off for large cameras.

Prompt length: episodes longer than ``max_prompt_steps`` are subsampled ``'uniform'`` (evenly spaced
frames over the whole episode, first and last included) or ``'truncate'`` (the first frames). Both are
deterministic, so a given episode always yields the same prompt frames.

Single-episode tasks have no *other* episode to prompt with: :class:`PromptBankError` unless
``allow_same_episode=True``, in which case the query's own episode is the prompt (warned once per task).

Reproducibility: draws come from ``numpy.random.default_rng([seed, rank])``; ``rank`` defaults to the
process rank of ``torch.distributed`` / ``accelerate`` (env ``RANK``), so each training process has its
own stream and a rerun with the same seed draws the same prompts.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from lerobot_histat.datasets.episode_progress import progress

logger = logging.getLogger(__name__)

__all__ = ["PromptBank", "PromptBankError", "PromptEpisode", "subsample_indices", "process_rank"]


class PromptBankError(ValueError):
    """No usable prompt demonstration (unknown task, single-episode task, missing dataset ...)."""


def process_rank() -> int:
    """Rank of this training process (0 when not distributed)."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank()
    return int(os.environ.get("RANK", os.environ.get("LOCAL_RANK", "0")))


def subsample_indices(length: int, max_steps: int, mode: str = "uniform") -> np.ndarray:
    """Frame offsets ``0..length-1`` kept for a prompt of at most ``max_steps`` steps."""
    if length <= max_steps:
        return np.arange(length)
    if mode == "uniform":
        return np.unique(np.linspace(0, length - 1, max_steps).round().astype(np.int64))
    if mode == "truncate":
        return np.arange(max_steps)
    raise ValueError(f"prompt subsample mode must be 'uniform' or 'truncate', got {mode!r}")


@dataclass
class PromptEpisode:
    """One prompt demonstration, unnormalised, as the dataset stores it.

    ``data`` maps feature keys (state, env state, cameras, ``action``) to ``(M, *shape)`` tensors;
    ``timestamps`` ``(M,)`` = frame_index / (episode_length - 1), what the tokenizer gets.
    """

    episode_index: int
    task_index: int
    data: dict[str, Tensor]
    timestamps: Tensor
    episode_length: int

    @property
    def n_steps(self) -> int:
        return int(self.timestamps.shape[0])


class PromptBank:
    """Episodes of a LeRobotDataset grouped by task, with reproducible "another episode" sampling.

    Args:
        dataset: an opened ``LeRobotDataset`` (all episodes), or use :meth:`from_repo`.
        state_keys: non-image observation keys to load (``observation.state``, ``observation.environment_state``).
        image_keys: camera keys to load (decoded on demand).
        max_prompt_steps, subsample: prompt length cap and how to apply it (see module docstring).
        allow_same_episode: fallback for single-episode tasks (see module docstring).
        seed, rank: RNG stream ``default_rng([seed, rank])``; ``rank=None`` -> :func:`process_rank`.
        cache_images: keep decoded prompt images per episode.
    """

    def __init__(self, dataset, state_keys: list[str], image_keys: list[str], max_prompt_steps: int = 48,
                 subsample: str = "uniform", allow_same_episode: bool = False, seed: int = 0,
                 rank: int | None = None, cache_images: bool = True):
        self.dataset = dataset
        self.state_keys, self.image_keys = list(state_keys), list(image_keys)
        self.max_prompt_steps, self.subsample = int(max_prompt_steps), subsample
        subsample_indices(2, 1, subsample)  # validate the mode early
        self.allow_same_episode, self.cache_images = allow_same_episode, cache_images
        self.seed, self.rank = seed, process_rank() if rank is None else rank
        self.rng = np.random.default_rng([int(seed), int(self.rank)])
        self._image_cache: dict[int, dict[str, Tensor]] = {}
        self._warned: set[int] = set()

        meta = dataset.meta
        missing = [k for k in [*self.state_keys, *self.image_keys, "action"] if k not in meta.features]
        if missing:
            raise PromptBankError(
                f"prompt dataset {meta.repo_id!r} (root {meta.root}) has no feature(s) {missing}; its features "
                f"are {sorted(meta.features)}. Use a prompt dataset recorded with the training features."
            )
        self.task_text: dict[int, str] = {int(i): str(t) for t, i in zip(meta.tasks.index, meta.tasks["task_index"])}
        self.task_of_text = {t: i for i, t in self.task_text.items()}
        eps = meta.episodes.with_format("numpy")
        self.episode_from = {int(e): int(f) for e, f in zip(eps["episode_index"], eps["dataset_from_index"])}
        self.episode_len = {int(e): int(n) for e, n in zip(eps["episode_index"], eps["length"])}
        self.episode_task: dict[int, int] = {}
        for e, tasks in zip(meta.episodes["episode_index"], meta.episodes["tasks"]):
            self.episode_task[int(e)] = self.task_of_text[str(tasks[0])]
        self.episodes_by_task: dict[int, list[int]] = {}
        for e, t in sorted(self.episode_task.items()):
            self.episodes_by_task.setdefault(t, []).append(e)

        cols = dataset.hf_dataset.select_columns([*self.state_keys, "action", "index"]).with_format("numpy")[:]
        order = np.argsort(cols["index"])
        if not np.array_equal(cols["index"][order], np.arange(len(order)) + int(cols["index"].min())):
            raise PromptBankError(
                "the prompt dataset must be opened with all its episodes (its frame indices have gaps); "
                "open it without `episodes=`"
            )
        self._index0 = int(cols["index"].min())
        self.arrays: dict[str, np.ndarray] = {
            k: np.asarray(cols[k], dtype=np.float32)[order] for k in [*self.state_keys, "action"]
        }
        logger.info("prompt bank over %s: %d tasks, %d episodes, %.1f MB of state/action arrays",
                    meta.repo_id, len(self.episodes_by_task), len(self.episode_task),
                    sum(a.nbytes for a in self.arrays.values()) / 1e6)

    @classmethod
    def from_repo(cls, repo_id: str, root: str | Path | None, **kwargs) -> PromptBank:
        """Open a LOCAL LeRobotDataset (nothing is downloaded: HF_HUB_OFFLINE should be set)."""
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        if root is not None and not (Path(root) / "meta" / "info.json").is_file():
            raise PromptBankError(
                f"prompt dataset {repo_id!r} is not on disk at {root}: set --policy.prompt_dataset_root to the "
                "folder of the LeRobotDataset the prompts come from (the training dataset by default), or "
                "give the policy prompts from Python with policy.use_prompts(<dataset folder>)"
            )
        try:
            ds = LeRobotDataset(repo_id, root=root)
        except Exception as e:  # noqa: BLE001 - re-raised with the fix
            raise PromptBankError(
                f"could not open prompt dataset {repo_id!r} (root {root}): {e}. Set "
                "--policy.prompt_dataset_repo_id/--policy.prompt_dataset_root to a local LeRobotDataset."
            ) from e
        return cls(ds, **kwargs)

    # -- lookups -------------------------------------------------------------------------------------
    @property
    def tasks(self) -> list[str]:
        return [self.task_text[i] for i in sorted(self.task_text)]

    def task_index(self, task: str) -> int:
        """Task index of a task text (exact match after stripping whitespace)."""
        key = task.strip()
        for t, i in self.task_of_text.items():
            if t.strip() == key:
                return i
        raise PromptBankError(
            f"the prompt dataset {self.dataset.meta.repo_id!r} has no episode for task {task!r}; its tasks are "
            f"{self.tasks}. Pass --policy.prompt_task=<one of them>, or take the prompts from a dataset with "
            "demonstrations of this task: --policy.prompt_dataset_root=<its folder> (Python: "
            "policy.use_prompts(<its folder>))"
        )

    def episodes_of_task(self, task_index: int) -> list[int]:
        eps = self.episodes_by_task.get(int(task_index), [])
        if not eps:
            raise PromptBankError(f"no episode with task_index {task_index} in the prompt dataset "
                                  f"(known task indices: {sorted(self.episodes_by_task)})")
        return eps

    # -- sampling ------------------------------------------------------------------------------------
    def sample_episode(self, query_episode: int, task_index: int) -> int:
        """A uniformly drawn episode of ``task_index`` other than ``query_episode``."""
        eps = self.episodes_of_task(task_index)
        others = [e for e in eps if e != int(query_episode)]
        if others:
            return int(others[self.rng.integers(len(others))])
        if not self.allow_same_episode:
            raise PromptBankError(
                f"task {self.task_text.get(int(task_index), task_index)!r} has a single episode "
                f"({eps}), so there is no other demonstration to prompt with. Record more episodes, or set "
                "--policy.allow_same_episode_prompt=true to let the episode prompt itself"
            )
        if int(task_index) not in self._warned:
            logger.warning("task %s has one episode: it is used as its own prompt", int(task_index))
            self._warned.add(int(task_index))
        return int(eps[0])

    def get_episode(self, episode_index: int) -> PromptEpisode:
        """The (subsampled) prompt frames of one episode."""
        e = int(episode_index)
        if e not in self.episode_len:
            raise PromptBankError(f"episode {e} is not in the prompt dataset (it has {len(self.episode_len)} "
                                  f"episodes: {min(self.episode_len)}..{max(self.episode_len)})")
        n = self.episode_len[e]
        offs = subsample_indices(n, self.max_prompt_steps, self.subsample)
        rows = self.episode_from[e] - self._index0 + offs
        data = {k: torch.from_numpy(self.arrays[k][rows]) for k in [*self.state_keys, "action"]}
        data.update(self._images(e, rows))
        ts = torch.from_numpy(progress(offs, n))
        return PromptEpisode(e, self.episode_task[e], data, ts, n)

    def _images(self, episode: int, rows: np.ndarray) -> dict[str, Tensor]:
        if not self.image_keys:
            return {}
        if episode in self._image_cache:
            return self._image_cache[episode]
        frames = [self.dataset[int(r)] for r in rows]  # row position == frame index (all episodes)
        out = {k: torch.stack([f[k] for f in frames]).float() for k in self.image_keys}
        if self.cache_images:
            self._image_cache[episode] = out
        return out

    def sample(self, query_episodes: Tensor, task_indices: Tensor) -> tuple[dict[str, Tensor], list[int]]:
        """Prompts for a batch: a different episode of the same task per query sample.

        Returns ``(batch, episodes)``; ``batch`` is :meth:`collate` of the drawn episodes.
        """
        eps = [self.sample_episode(int(q), int(t)) for q, t in zip(query_episodes.tolist(), task_indices.tolist(),
                                                                    strict=True)]
        return self.collate([self.get_episode(e) for e in eps]), eps

    def sample_shared(self, query_episodes: Tensor | np.ndarray, task_indices: Tensor | np.ndarray,
                      queries_per_prompt: int) -> tuple[list[int], np.ndarray]:
        """Prompts shared by several queries: ``(prompt episodes (G,), prompt_index (B,))``.

        Per task, ``ceil(n_queries / queries_per_prompt)`` distinct episodes are drawn; query ``b`` gets
        prompt ``prompt_index[b]``, never its own episode (an extra episode is drawn when every chosen one
        is the query's own). ``queries_per_prompt=1`` gives every query a prompt of its own.
        """
        if queries_per_prompt < 1:
            raise ValueError(f"queries_per_prompt must be >= 1, got {queries_per_prompt}")
        q_eps = np.asarray(query_episodes, dtype=np.int64).reshape(-1)
        tasks = np.asarray(task_indices, dtype=np.int64).reshape(-1)
        chosen: list[int] = []
        index = np.empty(len(q_eps), dtype=np.int64)
        for t in np.unique(tasks):
            rows = np.nonzero(tasks == t)[0]
            eps = np.asarray(self.episodes_of_task(int(t)))
            n = min(len(eps), -(-len(rows) // queries_per_prompt))
            # Prefer episodes no query of the group comes from (then no query can meet its own).
            free = np.setdiff1d(eps, q_eps[rows])
            if len(free) >= n:
                group = [int(e) for e in self.rng.choice(free, size=n, replace=False)]
            else:
                rest = self.rng.choice(np.setdiff1d(eps, free), size=n - len(free), replace=False)
                group = [int(e) for e in np.concatenate([free, rest])]
            for j, r in enumerate(rows):
                fits = [k for k, e in enumerate(group) if e != q_eps[r]]
                if not fits:  # every drawn prompt is this query's own episode: draw another one
                    group.append(self.sample_episode(int(q_eps[r]), int(t)))
                    fits = [len(group) - 1]
                index[r] = len(chosen) + fits[j % len(fits)]
            chosen += group
        return chosen, index

    def library(self, episodes_per_task: int) -> list[PromptEpisode]:
        """The first ``episodes_per_task`` episodes of every task (the prompts a checkpoint carries)."""
        return [self.get_episode(e) for t in sorted(self.episodes_by_task)
                for e in self.episodes_by_task[t][:episodes_per_task]]

    @staticmethod
    def collate(prompts: list[PromptEpisode]) -> dict[str, Tensor]:
        """Right-pad prompts to the longest: keys ``(B, M, ...)``, ``timestamps (B, M)``,
        ``prompt_is_pad (B, M)`` (True = padding; padded steps repeat the last real step)."""
        m = max(p.n_steps for p in prompts)
        out: dict[str, list[Tensor]] = {k: [] for k in prompts[0].data}
        ts, pad = [], []
        for p in prompts:
            extra = m - p.n_steps
            for k, v in p.data.items():
                out[k].append(torch.cat([v, v[-1:].expand(extra, *v.shape[1:])]) if extra else v)
            ts.append(torch.cat([p.timestamps, p.timestamps[-1:].expand(extra)]) if extra else p.timestamps)
            pad.append(torch.arange(m) >= p.n_steps)
        batch = {k: torch.stack(v) for k, v in out.items()}
        batch["timestamps"] = torch.stack(ts)
        batch["prompt_is_pad"] = torch.stack(pad)
        return batch
