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
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from lerobot_histat.datasets.prompt_bank import PromptBank, PromptBankError
from lerobot_histat.policies.entity_tokens import FeatureNamesMismatchError, check_feature_names
from lerobot_histat.policies.icrt_histat.configuration_icrt_histat import ACTION, ICRTHistatConfig
from lerobot_histat.policies.icrt_histat.rollout import PromptReadout
from lerobot_histat.policies.icrt_histat.processor_icrt_histat import (
    PROMPT,
    find_prompt_normalizer,
    library_tensors,
    prompt_keys,
)

logger = logging.getLogger(__name__)

__all__ = ["PromptLibrary", "PromptSource"]

PREPROCESSOR_CONFIG = "policy_preprocessor.json"  # lerobot.utils.constants.POLICY_PREPROCESSOR_DEFAULT_NAME


def split_prompt(batch: dict[str, Any]) -> dict[str, Tensor]:
    """The ``prompt.*`` entries of a batch, without the prefix."""
    return {k[len(PROMPT):]: v for k, v in batch.items() if k.startswith(PROMPT)}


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
    if config.feature_names:  # same shapes, other names or order: the values would be read as other objects
        try:
            check_feature_names(config.feature_names, {k: (meta.features.get(k) or {}).get("names")
                                                       for k in config.feature_names}, f"prompt dataset {name}")
        except FeatureNamesMismatchError as e:
            raise PromptBankError(str(e)) from None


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


class PromptSource:
    """Where a policy's rollout prompts come from, and which demonstration each environment reads.

    The library is, first that applies: one given with :meth:`use_dataset` (a user's dataset, or the one
    ``lerobot-eval --policy.prompt_dataset_root`` names), else the checkpoint's library that the pre-processor
    attaches to every observation. :meth:`choose` picks a row per environment by the observation's task text
    (or ``prompt_task``), then ``prompt_episode`` / ``prompt_sampling``; :meth:`tokens` encodes those rows.
    """

    #: options that decide which demonstrations the prompts are and how they are cut: the checkpoint's own
    #: library was made with the saved values, so changing one means reading the prompts from their dataset
    SOURCE_OPTIONS = ("prompt_dataset_root", "prompt_dataset_repo_id", "max_prompt_steps", "prompt_subsample",
                      "prompt_library_episodes_per_task")
    CHOICE_OPTIONS = ("prompt_task", "prompt_episode", "prompt_sampling")
    FIX = ("lerobot-eval --policy.prompt_dataset_root=<folder of a LeRobotDataset with demonstrations of it> "
           "(Python: policy.use_prompts(<folder>))")

    def __init__(self, config: ICRTHistatConfig):
        self.config = config
        self.library: PromptLibrary | None = None
        self.checkpoint: tuple[str, str | None] | None = None  # (path, revision) the policy was loaded from
        self.reset()

    def reset(self) -> None:
        self._draws = np.random.default_rng(self.config.seed)

    def use_dataset(self, dataset_or_root, *, repo_id: str | None = None, episodes: list[int] | None = None,
                    preprocessor=None) -> PromptLibrary:
        """Read the prompts from a local dataset (:meth:`PromptLibrary.from_dataset`), normalised with the
        checkpoint's pre-processor unless ``preprocessor`` is given."""
        path, revision = self.checkpoint or (None, None)
        if self.config.pretrained_path is not None:
            path = str(self.config.pretrained_path)
        self.library = PromptLibrary.from_dataset(self.config, dataset_or_root, repo_id=repo_id, episodes=episodes,
                                                  preprocessor=preprocessor, pretrained_path=path, revision=revision)
        return self.library

    def honour_options(self, saved: ICRTHistatConfig) -> None:
        """Compare the (overridden) config with the checkpoint's saved one; act on or refuse what changed."""
        cfg = self.config

        def value(c, name):
            v = getattr(c, name, None)
            return os.path.normpath(os.path.expanduser(str(v))) if name == "prompt_dataset_root" and v else v

        changed = [n for n in self.SOURCE_OPTIONS if value(cfg, n) != value(saved, n)]
        flags = lambda names: ", ".join(f"--policy.{n}={getattr(cfg, n)}" for n in names)  # noqa: E731
        if not cfg.use_prompt:
            asked = changed + [n for n in self.CHOICE_OPTIONS if value(cfg, n) != value(saved, n)]
            if asked:
                raise PromptBankError(
                    f"{flags(asked)}: this checkpoint was trained without prompts (use_prompt=false, the "
                    "BC-Transformer baseline), so prompt options cannot be honoured; drop them, or evaluate a "
                    "checkpoint trained with prompts"
                )
            return
        root, repo_id = cfg.prompt_dataset_root, cfg.prompt_dataset_repo_id
        if "prompt_dataset_repo_id" in changed and "prompt_dataset_root" not in changed:
            root = None  # a new repo id alone: LeRobot's local copy of it, not the training dataset's folder
        elif "prompt_dataset_root" in changed and "prompt_dataset_repo_id" not in changed:
            repo_id = None  # the training dataset's name would mislabel another folder
        if not changed:
            # A new prompt_episode: read it from the prompt dataset when that is here (the checkpoint's library
            # holds only the first few episodes per task); otherwise choose() looks for it in the library.
            on_disk = root is not None and os.path.isfile(os.path.join(os.path.expanduser(root), "meta", "info.json"))
            if cfg.prompt_episode is None or cfg.prompt_episode == saved.prompt_episode or not on_disk:
                return
            changed = ["prompt_episode"]
        try:
            self.use_dataset(root, repo_id=repo_id)
        except PromptBankError as e:
            raise PromptBankError(f"{flags(changed)}: cannot take the prompts from that dataset: {e}") from e

    def candidates(self, batch: dict[str, Any], device=None) -> tuple[dict[str, Any], str]:
        """The library to choose from (``prompt.*`` entries) and a description of it."""
        if self.library is not None:
            return self.library.batch(device), self.library.source
        if f"{PROMPT}task" not in batch:
            raise PromptBankError(
                "the observation carries no prompt library and the policy holds none: pass the observation through "
                "the icrt_histat pre-processor saved with the checkpoint (lerobot-eval does), or give the policy "
                "prompt demonstrations with policy.use_prompts(<dataset root>) (lerobot-eval: "
                "--policy.prompt_dataset_root=<dataset root>)"
            )
        return batch, "checkpoint's prompt library"

    def choose(self, batch: dict[str, Any], n: int) -> Tensor:
        """Library rows ``(n,)`` of the prompt each environment reads."""
        cfg = self.config
        lib, source = self.candidates(batch)
        texts = [t.strip() for t in lib[f"{PROMPT}task"]]
        episodes = lib[f"{PROMPT}episode_index"].tolist()
        tasks = batch.get("task")
        tasks = [tasks] * n if isinstance(tasks, str) else list(tasks) if tasks is not None else [None] * n
        rows = []
        for text in tasks:
            text = (cfg.prompt_task or text or "").strip()
            if not text:
                if len(set(texts)) != 1:
                    raise PromptBankError(
                        f"the observation carries no task text and the {source} holds {sorted(set(texts))}; "
                        "set --policy.prompt_task"
                    )
                text = texts[0]
            cands = [i for i, t in enumerate(texts) if t == text]
            if not cands:
                raise PromptBankError(
                    f"the {source} has no episode for task {text!r}; its tasks are {sorted(set(texts))}. Give the "
                    f"policy demonstrations of this task: {self.FIX}; or pass --policy.prompt_task=<one of them>"
                )
            if cfg.prompt_episode is not None:
                pick = [i for i in cands if episodes[i] == cfg.prompt_episode]
                if not pick:
                    raise PromptBankError(
                        f"--policy.prompt_episode={cfg.prompt_episode} is not among the prompt demonstrations of "
                        f"task {text!r} in the {source} (episodes {[episodes[i] for i in cands]}); pick one of "
                        f"those, or take the prompts from the dataset that holds it: {self.FIX}"
                    )
                rows.append(pick[0])
            elif cfg.prompt_sampling == "random":
                rows.append(cands[int(self._draws.integers(len(cands)))])
            else:
                rows.append(cands[0])
        return torch.tensor(rows, dtype=torch.long)

    def tokens(self, model, batch: dict[str, Any], n: int, device) -> tuple[Tensor, Tensor, PromptReadout]:
        """Prompt tokens ``(n, P, d_model)`` and validity ``(n, P)`` of the chosen rows (empty without prompts),
        and what else the queries read from those prompts (:class:`~.rollout.PromptReadout`)."""
        if not self.config.use_prompt:
            return (torch.zeros(n, 0, self.config.d_model, device=device),
                    torch.zeros(n, 0, dtype=torch.bool, device=device), PromptReadout())
        rows = self.choose(batch, n).to(device)
        lib, _ = self.candidates(batch, device)
        prompt = {k: v.index_select(0, rows) for k, v in split_prompt(lib).items() if isinstance(v, Tensor)}
        p_x, p_valid, _, readout = model.prompt_tokens(prompt, with_losses=False)
        return p_x, p_valid, readout
