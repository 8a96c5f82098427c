"""Pre/post-processors of ``icrt_histat``: LeRobot's default pipeline plus three steps of our own.

Pre-processor (every training batch and every rollout observation goes through it)::

    rename -> add batch dim -> ICRTObservationCheckStep -> device -> ICRTContextStep
           -> normalise (query, LeRobot's NormalizerProcessorStep) -> ICRTPromptNormalizerStep

- :class:`ICRTObservationCheckStep` checks every observation feature against the policy's config first, so
  a checkpoint used on the wrong env fails with the feature, both shapes and the fix, not deep inside
  normalisation.
- :class:`ICRTContextStep` adds what an ICRT sample needs besides its own frames. In training (a batch with
  ``action`` windows and ``episode_index``): prompt demonstrations of the same task -- other episodes,
  shared by up to ``queries_per_prompt`` query windows -- as ``prompt.*`` keys plus ``prompt_index (B,)``
  naming each query's prompt, and ``action_timestamps`` (episode progress of every action in the window,
  what HiST-AT's temporal decoder reconstructs). At inference: the prompt *library* -- a few
  demonstrations per task, stored in the checkpoint (``policy_preprocessor_step_*.safetensors``), so a
  checkpoint evaluates anywhere without its training dataset; the policy picks one per environment by the
  task text (``--policy.prompt_task`` / ``prompt_episode`` / ``prompt_sampling``). A policy given prompts of
  its own (``ICRTHistatPolicy.use_prompts``, ``prompts.py``) reads those instead.
- :class:`ICRTPromptNormalizerStep` normalises the ``prompt.*`` features with the same statistics and
  LeRobot code as the query.

Post-processor: unnormalise ``action`` -> (``snap_binary_actions``: snap two-valued dimensions,
``policies/binary_actions.py``) -> CPU.

Prompt keys (``G`` prompts of ``M`` steps): ``prompt.<feature>`` ``(G, M, ...)`` for the state, env-state,
camera and ``action`` features, ``prompt.timestamps (G, M)`` (frame / (episode length - 1)),
``prompt.is_pad (G, M)``, ``prompt.episode_index (G,)``, ``prompt.task_index (G,)``, ``prompt.task``
(list of G task texts).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import torch
from lerobot.configs.types import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    NormalizerProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
)
from lerobot.processor.converters import create_transition
from lerobot.processor import TransitionKey
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines
from lerobot.utils.constants import OBS_ENV_STATE
from torch import Tensor

from lerobot_histat.datasets.episode_progress import EpisodeTable
from lerobot_histat.datasets.prompt_bank import PromptBank, PromptBankError, PromptEpisode
from lerobot_histat.policies.binary_actions import snap_step_for
from lerobot_histat.policies.icrt_histat.configuration_icrt_histat import ACTION, ICRTHistatConfig
from lerobot_histat.policies.observation_checks import ObservationMismatchError, check_observation  # noqa: F401 (re-exported)

logger = logging.getLogger(__name__)

PROMPT = "prompt."
PROMPT_INDEX = "prompt_index"
ACTION_TIMESTAMPS = "action_timestamps"
# Which inference library the prompt.* tensors of a batch are (changes whenever the library does): the prompt
# normaliser normalises a library once and reuses the result while this value stays the same.
PROMPT_LIBRARY_VERSION = "prompt_library_version"


def prompt_keys(config: ICRTHistatConfig) -> tuple[list[str], list[str]]:
    """The observation features a prompt demonstration carries besides ``action``: (non-image, camera) keys."""
    return ([k for k, ft in config.input_features.items() if ft.type is not FeatureType.VISUAL],
            sorted(config.image_features))


def library_tensors(prompts: list[PromptEpisode]) -> dict[str, Tensor]:
    """Unnormalised demonstrations -> the ``prompt.*`` tensors of an inference library (right-padded)."""
    if not prompts:
        raise PromptBankError("a prompt library needs at least one prompt demonstration")
    batch = PromptBank.collate(prompts)
    lib = {f"{PROMPT}{k}": v for k, v in batch.items() if k not in ("timestamps", "prompt_is_pad")}
    lib[f"{PROMPT}timestamps"] = batch["timestamps"]
    lib[f"{PROMPT}is_pad"] = batch["prompt_is_pad"]
    lib[f"{PROMPT}episode_index"] = torch.tensor([p.episode_index for p in prompts])
    lib[f"{PROMPT}task_index"] = torch.tensor([p.task_index for p in prompts])
    lib[f"{PROMPT}episode_length"] = torch.tensor([p.episode_length for p in prompts])
    return lib


def _comp(transition) -> dict[str, Any]:
    return dict(transition.get(TransitionKey.COMPLEMENTARY_DATA) or {})


def is_training_sample(transition) -> bool:
    """Training vs inference, said in one place: a LeRobotDataset training sample (what lerobot-train feeds the
    pre-processor) carries action WINDOWS ``(B, T, A)``; a rollout observation (lerobot-eval, ``select_action``)
    carries no action, or the executed actions of a window with no dataset bookkeeping (``episode_index``)."""
    action = transition.get(TransitionKey.ACTION)
    return isinstance(action, Tensor) and action.ndim == 3 and "episode_index" in _comp(transition)


@ProcessorStepRegistry.register("icrt_histat_observation_check")
@dataclass
class ICRTObservationCheckStep(ProcessorStep):
    """Checks each observation feature's per-step shape against the policy config (before normalisation).

    ``features``: ``{key: shape}`` of the policy's input features. At inference an observation key the
    policy never saw is an error too (training batches may carry extra dataset columns), except the
    ``ignored`` keys, which the policy leaves out on purpose (``--policy.use_env_state=false``).
    """

    features: dict[str, list[int]] = field(default_factory=dict)
    ignored: list[str] = field(default_factory=list)

    def __call__(self, transition):
        obs = transition.get(TransitionKey.OBSERVATION) or {}
        if not obs:  # e.g. actions only (normalising a demonstration's actions)
            return transition
        check_observation(self.features, obs, unknown_keys=not is_training_sample(transition), ignored=self.ignored)
        return transition

    def get_config(self) -> dict[str, Any]:
        return {"features": {k: list(v) for k, v in self.features.items()}, "ignored": list(self.ignored)}

    def transform_features(self, features):
        return features


@ProcessorStepRegistry.register("icrt_histat_context")
@dataclass
class ICRTContextStep(ProcessorStep):
    """Adds prompts and action timestamps (see the module docstring).

    Args:
        repo_id, root: the LeRobotDataset training prompts come from (the policy fills them in from the
            training dataset; opened lazily, never downloaded when ``HF_HUB_OFFLINE`` is set).
        state_keys, image_keys: the features a prompt carries besides ``action``.
        action_offsets: the policy's ``action_delta_indices`` (frame offsets of the action window), for the
            episode progress of each action.
        use_prompt: False for the BC-Transformer baseline (timestamps only).
        max_prompt_steps, subsample, allow_same_episode, seed: see :class:`PromptBank`.
        queries_per_prompt: training query windows of the same task sharing one prompt.
        library_episodes_per_task: demonstrations per task kept for inference (saved with the checkpoint).
    """

    repo_id: str | None = None
    root: str | None = None
    state_keys: list[str] = field(default_factory=list)
    image_keys: list[str] = field(default_factory=list)
    action_offsets: list[int] = field(default_factory=lambda: [0])
    use_prompt: bool = True
    max_prompt_steps: int = 48
    subsample: str = "uniform"
    allow_same_episode: bool = False
    seed: int = 1000
    queries_per_prompt: int = 8
    library_episodes_per_task: int = 4
    library_tasks: list[str] = field(default_factory=list)

    def __post_init__(self):
        self._bank: PromptBank | None = None
        self._library: dict[str, Tensor] | None = None
        self._library_device: dict[str, Tensor] | None = None
        self._offsets = torch.tensor(self.action_offsets, dtype=torch.long)
        self._library_version = 0

    # -- sources -------------------------------------------------------------------------------------
    def bank(self) -> PromptBank:
        """The training dataset's prompt bank (opened on first use)."""
        if self._bank is None:
            if self.repo_id is None:
                raise PromptBankError(
                    "no prompt dataset: the pre-processor's icrt_histat_context step has no repo_id/root. Build the "
                    "processors from a policy created from a dataset (make_policy(cfg, ds_meta=...), as lerobot-train "
                    "does), or give the policy its prompts with policy.use_prompts(<dataset root>) "
                    "(lerobot-eval: --policy.prompt_dataset_root=<dataset root>)"
                )
            self._bank = PromptBank.from_repo(
                self.repo_id, self.root, state_keys=self.state_keys, image_keys=self.image_keys,
                max_prompt_steps=self.max_prompt_steps, subsample=self.subsample,
                allow_same_episode=self.allow_same_episode, seed=self.seed,
            )
            self._episodes = EpisodeTable(self._bank.episode_from, self._bank.episode_len)
        return self._bank

    def use_dataset(self, repo_id: str, root: str | None) -> None:
        """Draw training prompts (and timestamps) from another LeRobotDataset, e.g. to fine-tune a checkpoint on
        new data or to compute a validation loss on held-out demonstrations."""
        self.repo_id, self.root, self._bank = repo_id, None if root is None else str(root), None

    def set_library(self, prompts: list[PromptEpisode], tasks: list[str]) -> None:
        """Use these (unnormalised) demonstrations as the inference prompts; ``tasks[i]`` is the task text
        of ``prompts[i]``."""
        self._library, self._library_device = library_tensors(prompts), None
        self.library_tasks = list(tasks)
        self._library_version += 1

    def library(self) -> dict[str, Tensor]:
        """The inference library; built from the prompt dataset the first time it is needed (the factory asks for
        it when it builds a training pipeline, so that every saved checkpoint carries it)."""
        if self._library is None:
            bank = self.bank()
            prompts = bank.library(self.library_episodes_per_task)
            self.set_library(prompts, [bank.task_text[p.task_index] for p in prompts])
        return self._library

    # -- the step ------------------------------------------------------------------------------------
    def __call__(self, transition):
        comp = _comp(transition)
        obs = transition.get(TransitionKey.OBSERVATION) or {}
        device = next((v.device for v in obs.values() if isinstance(v, Tensor)), torch.device("cpu"))
        if is_training_sample(transition):
            comp.update(self._training_context(comp, device))
        elif self.use_prompt and (self._library is not None or self.repo_id is not None):
            # Without either the policy needs prompts of its own (policy.use_prompts); it says so if it has none.
            comp.update(self._inference_library(device))
        transition = dict(transition)
        transition[TransitionKey.COMPLEMENTARY_DATA] = comp
        return transition

    def _training_context(self, comp: dict[str, Any], device) -> dict[str, Any]:
        for key in ("index", "task_index"):
            if key not in comp:
                raise ValueError(f"an icrt_histat training batch needs {key!r} (LeRobotDataset provides it)")
        bank = self.bank()
        ep = torch.as_tensor(comp["episode_index"]).long().cpu().reshape(-1)
        progress = self._episodes.window_progress(ep, comp["index"], self._offsets)
        out: dict[str, Any] = {ACTION_TIMESTAMPS: progress.to(device)}
        if self.use_prompt:
            episodes, index = bank.sample_shared(ep.numpy(), torch.as_tensor(comp["task_index"]).cpu().numpy(),
                                                 self.queries_per_prompt)
            prompts = [bank.get_episode(e) for e in episodes]
            batch = PromptBank.collate(prompts)
            for k, v in batch.items():
                name = {"timestamps": "timestamps", "prompt_is_pad": "is_pad"}.get(k, k)
                out[f"{PROMPT}{name}"] = v.to(device)
            out[f"{PROMPT}episode_index"] = torch.tensor(episodes, device=device)
            out[f"{PROMPT}task_index"] = torch.tensor([p.task_index for p in prompts], device=device)
            out[PROMPT_INDEX] = torch.from_numpy(index).to(device)
        return out

    def _inference_library(self, device) -> dict[str, Any]:
        lib = self.library()
        if self._library_device is None or next(iter(self._library_device.values())).device != device:
            # Cached per device: the same tensor objects every call, so the prompt normaliser caches too.
            self._library_device = {k: v.to(device) for k, v in lib.items()}
        return {**self._library_device, f"{PROMPT}task": list(self.library_tasks),
                PROMPT_LIBRARY_VERSION: (id(self), self._library_version, str(device))}

    # -- (de)serialisation ---------------------------------------------------------------------------
    # Serialisation reads no dataset: the library is whatever was built (or loaded) before saving.
    def get_config(self) -> dict[str, Any]:
        return {
            "repo_id": self.repo_id, "root": self.root, "state_keys": self.state_keys,
            "image_keys": self.image_keys, "action_offsets": list(self.action_offsets),
            "use_prompt": self.use_prompt, "max_prompt_steps": self.max_prompt_steps,
            "subsample": self.subsample, "allow_same_episode": self.allow_same_episode, "seed": self.seed,
            "queries_per_prompt": self.queries_per_prompt,
            "library_episodes_per_task": self.library_episodes_per_task, "library_tasks": self.library_tasks,
        }

    def state_dict(self) -> dict[str, Tensor]:
        if self._library is None and self.use_prompt:
            logger.warning("saving an icrt_histat pre-processor without a prompt library: the checkpoint will need "
                           "prompts at evaluation (--policy.prompt_dataset_root=..., or policy.use_prompts(...))")
        return {} if self._library is None else {k: v.contiguous() for k, v in self._library.items()}

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        if state:
            self._library, self._library_device = {k: v.clone() for k, v in state.items()}, None
            self._library_version += 1

    def transform_features(self, features):
        return features


@ProcessorStepRegistry.register("icrt_histat_prompt_normalizer")
@dataclass
class ICRTPromptNormalizerStep(NormalizerProcessorStep):
    """Normalises the ``prompt.*`` features exactly as LeRobot's normaliser does the query (same class, same
    statistics). An inference library is normalised once and reused while its ``prompt_library_version`` (set by
    the context step) stays the same; training prompts are normalised every batch."""

    def __post_init__(self):
        super().__post_init__()
        self._cache: tuple[Any, dict[str, Tensor]] | None = None

    def __call__(self, transition):
        comp = _comp(transition)
        keys = [k for k in comp if k.startswith(PROMPT) and k[len(PROMPT):] in self.features]
        if not keys:
            return transition
        version = comp.get(PROMPT_LIBRARY_VERSION)
        if version is not None and self._cache is not None and self._cache[0] == version:
            comp.update(self._cache[1])
        else:
            done = self.normalize_prompts({k: comp[k] for k in keys})
            if version is not None:
                self._cache = (version, done)
            comp.update(done)
        transition = dict(transition)
        transition[TransitionKey.COMPLEMENTARY_DATA] = comp
        return transition

    def normalize_prompts(self, prompt: dict[str, Any]) -> dict[str, Any]:
        """``prompt.*`` entries -> the same entries with every policy feature normalised (others are passed
        through unchanged; nothing is cached)."""
        keys = [k for k in prompt if k.startswith(PROMPT) and k[len(PROMPT):] in self.features]
        obs = {k[len(PROMPT):]: prompt[k] for k in keys if k != f"{PROMPT}{ACTION}"}
        sub = NormalizerProcessorStep.__call__(
            self, create_transition(observation=obs or None, action=prompt.get(f"{PROMPT}{ACTION}")))
        done = dict(prompt)
        done.update({f"{PROMPT}{k}": v for k, v in (sub[TransitionKey.OBSERVATION] or {}).items()})
        if sub[TransitionKey.ACTION] is not None:
            done[f"{PROMPT}{ACTION}"] = sub[TransitionKey.ACTION]
        return done

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def _find_step(preprocessor: PolicyProcessorPipeline, cls: type, name: str, fix: str):
    """The pipeline's step of class ``cls`` (registered as ``name``), or an error saying how to get one."""
    for step in preprocessor.steps:
        if isinstance(step, cls):
            return step
    raise ValueError(f"this pre-processor has no {name} step; {fix}")


def find_prompt_normalizer(preprocessor: PolicyProcessorPipeline) -> ICRTPromptNormalizerStep:
    return _find_step(preprocessor, ICRTPromptNormalizerStep, "icrt_histat_prompt_normalizer",
                      "pass the pre-processor of an icrt_histat checkpoint (saved with it) or one built by "
                      "make_icrt_histat_pre_post_processors")


def find_context_step(preprocessor: PolicyProcessorPipeline) -> ICRTContextStep:
    return _find_step(preprocessor, ICRTContextStep, "icrt_histat_context",
                      "build it with make_icrt_histat_pre_post_processors (or load an icrt_histat checkpoint's "
                      "processors)")


def use_prompts(preprocessor: PolicyProcessorPipeline, *, dataset=None, episodes: list[int] | None = None,
                prompts: list[PromptEpisode] | None = None, tasks: list[str] | None = None) -> None:
    """Choose the inference prompts an ``icrt_histat`` pre-processor attaches to every observation (low level).

    The documented way to prompt a checkpoint with other demonstrations is the policy's own
    :meth:`ICRTHistatPolicy.use_prompts` (``lerobot-eval --policy.prompt_dataset_root=...``); a policy given
    prompts that way uses them instead of the ones set here.

    Either ``dataset`` (a local ``LeRobotDataset`` with the training features) and ``episodes`` (indices in
    it; default: the first few per task), or ``prompts`` (:class:`PromptEpisode` objects, unnormalised, as a
    dataset stores them) with their ``tasks`` texts. The prompts are then normalised by the pre-processor
    like every observation; the policy picks one per environment by task text at ``reset()``.
    """
    step = find_context_step(preprocessor)
    if prompts is None:
        if dataset is None:
            raise ValueError("use_prompts needs dataset=... (with episodes=[...]) or prompts=[...] with tasks=[...]")
        bank = PromptBank(dataset, step.state_keys, step.image_keys, step.max_prompt_steps, step.subsample,
                          seed=step.seed, rank=0)
        prompts = ([bank.get_episode(e) for e in episodes] if episodes is not None
                   else bank.library(step.library_episodes_per_task))
        tasks = [bank.task_text[p.task_index] for p in prompts]
    if tasks is None or len(tasks) != len(prompts):
        raise ValueError("use_prompts(prompts=...) needs one task text per prompt: tasks=[...]")
    for p in prompts:
        missing = [k for k in [*step.state_keys, *step.image_keys, ACTION] if k not in p.data]
        if missing:
            raise ValueError(f"prompt demonstration lacks {missing}; the policy needs "
                             f"{[*step.state_keys, *step.image_keys, ACTION]}")
    step.set_library(prompts, tasks)


def make_icrt_histat_pre_post_processors(
    config: ICRTHistatConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    s = make_default_policy_processor_steps(config, dataset_stats)
    # Left out on purpose (--policy.use_env_state=false): the env still sends it; the policy never reads it.
    ignored = [] if OBS_ENV_STATE in config.input_features or config.use_env_state else [OBS_ENV_STATE]
    check = ICRTObservationCheckStep(features={k: list(ft.shape) for k, ft in config.input_features.items()},
                                     ignored=ignored)
    state_keys, image_keys = prompt_keys(config)
    context = ICRTContextStep(
        repo_id=config.prompt_dataset_repo_id, root=config.prompt_dataset_root,
        state_keys=state_keys, image_keys=image_keys, action_offsets=list(config.action_delta_indices),
        use_prompt=config.use_prompt, max_prompt_steps=config.max_prompt_steps, subsample=config.prompt_subsample,
        allow_same_episode=config.allow_same_episode_prompt, seed=config.seed,
        queries_per_prompt=config.queries_per_prompt,
        library_episodes_per_task=config.prompt_library_episodes_per_task,
    )
    if config.use_prompt and config.prompt_dataset_repo_id is not None:
        # A training pipeline: build the inference library now (it opens the prompt dataset, which training reads
        # anyway), so that every checkpoint saved from it carries its prompts and saving reads no dataset.
        context.library()
    prompt_norm = ICRTPromptNormalizerStep(
        features={**config.input_features, **config.output_features}, norm_map=config.normalization_mapping,
        stats=dataset_stats,
    )
    output_steps = [s.unnormalize, s.to_cpu]
    if config.snap_binary_actions:
        snap = snap_step_for(dataset_stats)
        logger.info("snap_binary_actions: action dimensions %s take two values in the training data; they are "
                    "snapped to them", snap.dims or "none")
        output_steps.insert(1, snap)
    return make_policy_processor_pipelines(
        input_steps=[s.rename_observations, s.add_batch_dim, check, s.to_device, context, s.normalize, prompt_norm],
        output_steps=output_steps,
    )
