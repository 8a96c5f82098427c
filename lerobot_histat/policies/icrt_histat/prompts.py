"""Inference prompts an ``icrt_histat`` policy holds itself: demonstrations of tasks from any local LeRobotDataset.

A checkpoint's pre-processor carries a prompt *library* of its training dataset (a few episodes per task).
:class:`PromptLibrary` is the other source: demonstrations read from a dataset the checkpoint never saw
(e.g. of a task it was not trained on), checked against the checkpoint's features and normalised exactly as
its pre-processor normalises prompts (its own ``icrt_histat_prompt_normalizer`` step and statistics).
``ICRTHistatPolicy.use_prompts`` builds one and the policy then chooses prompts from it instead of the
pre-processor's library (by task text, ``prompt_task``, ``prompt_episode``, ``prompt_sampling`` as usual);
``lerobot-eval --policy.prompt_dataset_root=...`` does the same through ``ICRTHistatPolicy.from_pretrained``.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from lerobot_histat.datasets.prompt_bank import PromptBank, PromptBankError
from lerobot_histat.policies.icrt_histat.configuration_icrt_histat import ACTION, ICRTHistatConfig
from lerobot_histat.policies.icrt_histat.processor_icrt_histat import (
    PROMPT,
    find_prompt_normalizer,
    library_tensors,
    prompt_keys,
)

logger = logging.getLogger(__name__)

__all__ = ["PromptLibrary"]

PREPROCESSOR_CONFIG = "policy_preprocessor.json"  # lerobot.utils.constants.POLICY_PREPROCESSOR_DEFAULT_NAME


def default_root(repo_id: str) -> Path:
    """Where LeRobot keeps a local copy of ``repo_id`` (``$HF_LEROBOT_HOME/<repo_id>``)."""
    from lerobot.utils.constants import HF_LEROBOT_HOME

    return Path(HF_LEROBOT_HOME) / repo_id


def open_dataset(root: str | Path | None, repo_id: str | None):
    """A LOCAL LeRobotDataset (never downloaded): ``root``, or LeRobot's local copy of ``repo_id``."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if root is None and repo_id is None:
        raise PromptBankError("no prompt dataset given: pass the folder of a local LeRobotDataset of demonstrations "
                              "(policy.use_prompts(root); lerobot-eval: --policy.prompt_dataset_root=<folder>)")
    root = Path(root).expanduser() if root is not None else default_root(repo_id)
    repo_id = repo_id or f"local/{root.name}"
    if not (root / "meta" / "info.json").is_file():
        what = "does not exist" if not root.exists() else "is not a LeRobotDataset (it has no meta/info.json)"
        raise PromptBankError(
            f"the prompt dataset folder {root} {what}. Point --policy.prompt_dataset_root (Python: "
            "policy.use_prompts(root)) at the folder of a local LeRobotDataset of demonstrations recorded with the "
            "checkpoint's observations and actions (e.g. lerobot-histat-record --root=<folder> ...)"
        )
    try:
        return LeRobotDataset(repo_id, root=root)
    except Exception as e:  # noqa: BLE001 - re-raised with the fix
        raise PromptBankError(f"could not open the prompt dataset at {root} ({type(e).__name__}: {e}); point "
                              "--policy.prompt_dataset_root at a local LeRobotDataset (v3)") from e


def check_prompt_features(config: ICRTHistatConfig, meta) -> None:
    """Every feature a prompt carries must exist in the dataset with the checkpoint's shape."""
    from lerobot.utils.feature_utils import dataset_to_policy_features

    have = dataset_to_policy_features(meta.features)
    state_keys, image_keys = prompt_keys(config)
    want = {k: config.input_features[k] for k in [*state_keys, *image_keys]}
    want[ACTION] = config.action_feature
    name = f"{meta.repo_id!r} at {meta.root}"
    fix = ("the prompt demonstrations must be recorded with the observations and actions the checkpoint was "
           "trained on (same env/robot, --env.obs_type and cameras): record them in that env "
           "(lerobot-histat-record), or train a checkpoint on data of this kind")
    for key, ft in want.items():
        if key not in have:
            raise PromptBankError(f"prompt dataset {name} has no feature {key!r}, which the checkpoint was trained "
                                  f"with (the dataset has {sorted(have)}); {fix}")
        if tuple(have[key].shape) != tuple(ft.shape):
            raise PromptBankError(f"prompt dataset {name}: feature {key!r} has shape {tuple(have[key].shape)} but "
                                  f"the checkpoint was trained with {tuple(ft.shape)}; {fix}")


def load_preprocessor(pretrained_path: str | Path, revision: str | None = None):
    """The checkpoint's own pre-processor (its prompt normaliser carries the training statistics), on CPU."""
    from lerobot.processor import PolicyProcessorPipeline

    return PolicyProcessorPipeline.from_pretrained(
        str(pretrained_path), config_filename=PREPROCESSOR_CONFIG, revision=revision,
        overrides={"device_processor": {"device": "cpu"}},
    )


class PromptLibrary:
    """Normalised prompt demonstrations with their task texts, as the policy reads them.

    ``tensors``: ``prompt.<feature> (G, M, ...)`` (normalised), ``prompt.timestamps``, ``prompt.is_pad``,
    ``prompt.episode_index``, ``prompt.task_index``, ``prompt.episode_length``; ``tasks``: G task texts;
    ``source``: where they come from (for messages). Build one with :meth:`from_dataset`.
    """

    def __init__(self, tensors: dict[str, Tensor], tasks: list[str], source: str):
        if len(tasks) != len(tensors[f"{PROMPT}episode_index"]):
            raise ValueError("a prompt library needs one task text per demonstration")
        self.tensors, self.tasks, self.source = tensors, [t.strip() for t in tasks], source
        self._on: dict[torch.device, dict[str, Tensor]] = {}

    @property
    def episodes(self) -> list[int]:
        return self.tensors[f"{PROMPT}episode_index"].tolist()

    def __len__(self) -> int:
        return len(self.tasks)

    def __repr__(self) -> str:
        return f"PromptLibrary({len(self)} demonstrations of {sorted(set(self.tasks))} from {self.source})"

    def batch(self, device: torch.device | str | None = None) -> dict[str, Any]:
        """The ``prompt.*`` entries (on ``device``, cached) and ``prompt.task``, as the pre-processor adds them."""
        device = torch.device(device if device is not None else "cpu")
        if device not in self._on:
            self._on[device] = {k: v.to(device) for k, v in self.tensors.items()}
        return {**self._on[device], f"{PROMPT}task": list(self.tasks)}

    @classmethod
    def from_dataset(cls, config: ICRTHistatConfig, dataset_or_root, *, repo_id: str | None = None,
                     episodes: list[int] | None = None, preprocessor=None, pretrained_path: str | Path | None = None,
                     revision: str | None = None) -> PromptLibrary:
        """Read, check and normalise prompts for a policy with ``config``.

        Args:
            dataset_or_root: an opened ``LeRobotDataset`` (all episodes) or the folder of a local one; None
                with ``repo_id``: LeRobot's local copy of it. Nothing is downloaded.
            episodes: episode indices to use; default ``[config.prompt_episode]`` when that is set, else the
                first ``config.prompt_library_episodes_per_task`` episodes of every task.
            preprocessor: the policy's pre-processor (its prompt normaliser is applied); default: the one saved
                with the checkpoint at ``pretrained_path``.
        """
        if not config.use_prompt:
            raise PromptBankError("this policy was trained without prompts (use_prompt=false, the BC-Transformer "
                                  "baseline): it cannot take prompt demonstrations; use a checkpoint trained with "
                                  "prompts")
        if preprocessor is None and pretrained_path is None:
            raise PromptBankError(
                "prompts are normalised with the checkpoint's training statistics, which live in its pre-processor: "
                "load the policy with ICRTHistatPolicy.from_pretrained(<checkpoint>) (its pre-processor is read "
                "from there), or pass preprocessor=<the policy's pre-processor>"
            )
        if hasattr(dataset_or_root, "meta") and hasattr(dataset_or_root, "hf_dataset"):
            ds = dataset_or_root
        else:
            ds = open_dataset(dataset_or_root, repo_id)
        check_prompt_features(config, ds.meta)
        state_keys, image_keys = prompt_keys(config)
        bank = PromptBank(ds, state_keys, image_keys, config.max_prompt_steps, config.prompt_subsample,
                          allow_same_episode=True, seed=config.seed, rank=0)
        name = f"{ds.meta.repo_id!r} at {ds.meta.root}"
        from_flag = episodes is None and config.prompt_episode is not None
        if from_flag:
            episodes = [config.prompt_episode]
        if episodes is None:
            prompts = bank.library(config.prompt_library_episodes_per_task)
        else:
            known = sorted(bank.episode_len)
            bad = [int(e) for e in episodes if int(e) not in bank.episode_len]
            if bad:
                what = (f"--policy.prompt_episode={bad[0]} is not an episode of" if from_flag
                        else f"episode(s) {bad} are not in")
                raise PromptBankError(
                    f"{what} the prompt dataset {name} (its episodes: {known[0]}..{known[-1]}); pick an episode of "
                    f"that dataset, or leave it out to take the first {config.prompt_library_episodes_per_task} "
                    "episodes of every task"
                )
            prompts = [bank.get_episode(int(e)) for e in episodes]
        tensors = library_tensors(prompts)
        if preprocessor is None:
            preprocessor = load_preprocessor(pretrained_path, revision)
        tensors = find_prompt_normalizer(preprocessor).normalize_prompts(tensors)
        lib = cls(tensors, [bank.task_text[p.task_index] for p in prompts], f"prompt dataset {name}")
        logger.info("prompts for the policy: %r", lib)
        return lib
