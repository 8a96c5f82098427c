"""Configuration of the ICRT in-context policy with a pluggable action tokenizer (LeRobot type ``icrt_histat``).

Layout and conventions follow ``lerobot/policies/act/configuration_act.py``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.configs.types import FeatureType
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig

from lerobot_histat.policies.config_utils import (
    check_tokenizer_options,
    default_tokenizer,
    invalid_config,
    leave_out_env_state,
    normalize_every_input,
    sync_tokenizer_action_dim,
)
from lerobot_histat.policies.object_pointer import POINTER_SOURCES
from lerobot_histat.policies.vision_trunks import VISION_BACKBONES
from lerobot_histat.policies.optim import FusedAdamWConfig
from lerobot_histat.tokenizers.base import TokenizerConfig

logger = logging.getLogger(__name__)

OBS_STATE = "observation.state"
OBS_ENV_STATE = "observation.environment_state"
ACTION = "action"
#: --policy.observation_tokens: one token per step, or a set of tokens per step (policies/entity_tokens.py)
OBSERVATION_TOKENS = ("step", "entities")


def _invalid(message: str) -> None:
    invalid_config("icrt_histat", message)


@PreTrainedConfig.register_subclass("icrt_histat")
@dataclass
class ICRTHistatConfig(PreTrainedConfig):
    """ICRT (Fu et al. 2024) in-context imitation policy; action tokens come from ``tokenizer``.

    Training sequence (one sample): a full *prompt* demonstration of the sample's task, taken from a
    DIFFERENT episode of the same ``task_index`` (see ``lerobot_histat.datasets.prompt_bank``), then the
    *query* window of the sample's own episode, interleaved as
    ``[o_p1, a_p1, ..., o_pM, a_pM, o_q1, a_q1, ..., o_qN, a_qN]`` with plain causal attention. The
    output at each query observation token predicts the next ``chunk_size`` actions (L1 loss); prompt
    positions get no loss.

    Query window: ``observation_delta_indices = range(-(n_query_steps - 1), 1)`` -- the window ENDS at the
    sampled frame (frames before the episode start are padded by LeRobot and masked), so a window is what a
    rollout shows the model at that frame: the prompt, then at most the last ``n_query_steps`` steps
    (rollouts keep a sliding window of that length, see ``RolloutContext``). ``action_delta_indices``
    covers the window's actions and the ``chunk_size - 1`` after it (query step i predicts actions
    i .. i+chunk_size-1), plus ``action_token_history`` past actions for chunk tokenizers (FAST).

    Prompts are shared: the ``B`` query windows of a batch read ``ceil(B_task / queries_per_prompt)``
    prompts per task (other episodes of that task), each encoded once.

    Args (why each default was chosen: docs/policies.md):
        n_obs_steps: observations per token; must be 1 (the query window is ``n_query_steps``).
        n_query_steps: query window N (steps) per training sample, and the longest query history a rollout
            keeps.
        chunk_size: actions predicted per query observation (ICRT: 16; 8 here).
        n_action_steps: steps between two chunk predictions (the network runs once per n_action_steps).
        normalization_mapping: LeRobot's normalisation per feature type (mean/std for all; prompts are
            normalised with the same statistics).
        d_model, n_layers, n_heads: decoder width, depth and attention heads (CPU-friendly default; the paper
            scale is 768 / 12 / 12).
        ffn_hidden: SwiGLU hidden width; None = about 8/3 d_model, rounded up to a multiple of 64.
        dropout: dropout in the decoder's attention and feed-forward outputs.
        max_seq_len: longest token sequence; None (default) = sized when the model is built, to
            ``tokens per step * (max_prompt_steps + n_query_steps)`` and at least 256. A value that does not fit
            is refused.
        observation_tokens: ``"step"`` (default): one token per step, an MLP over the whole state vector and
            pooled camera features. ``"entities"``: a set of tokens per step, one per entity of
            ``observation.environment_state`` found from its feature names by one rule (no declaration per env),
            one per cell of each camera's ResNet feature map, and the robot's token; see
            ``policies/entity_tokens.py`` and docs/in_context.md.
        entity_chunk_size: with ``"entities"`` and no usable feature names, the state is cut into chunks of
            this many features (the log says which rule was chosen).
        prompt_memory: with ``"entities"`` and prompts, each observation token (an entity, a camera cell)
            of every query step also carries a summary of what the prompt did with that same entity or cell: one
            network shared by all of them reads the entity's token, the robot's token and the action at each
            prompt frame, max-pooled over the frames (Duan et al. 2017's per-block context). "The gripper closed
            on this cube in the prompt" then sits on the cube's own token now, one attention hop from the
            robot's token, instead of a match the decoder must find across frames (docs/in_context.md).
        entity_pointer: with ``prompt_memory``, per kind of two or more alike entities (found from the names,
            e.g. the cubes, the zones), the head also reads the features of exactly the one entity whose prompt
            memory scores highest (``policies/object_pointer.py``'s pointer, straight-through argmax). Nothing is
            declared and no task text is read: the groups come from the names, the scores from the prompt, and
            only the action loss trains them. Attention blends; a grasp needs one cube's offset exactly.
        entity_pointer_per_step: the entity pointer picks again at every query step, from the decoder's state
            and each member's prompt memory (``StepPointerScore``), instead of once per prompt: for tasks that
            use alike objects in turn (StackOrder). Off: one pick per prompt (CubeToZone's measured recipe).
        entity_pointer_heads: picks per kind of alike entities, each with its own scores (2: the cube to move
            and the cube to set it on).
        entity_layout, feature_names: filled from the dataset when the policy is built (the entities found and
            the input features' names) and saved with the checkpoint; a prompt dataset whose names or their
            order differ is refused.
        state_noise_std: Gaussian noise (normalised units) added to the state inputs in training; 0 = off.
        use_env_state: False leaves ``observation.environment_state`` (the simulator's object poses) out of
            the inputs: the policy reads only cameras and proprioception, as on a real robot.
        env_state_kept: with ``use_env_state=false``, the parts of ``observation.environment_state`` still
            read, by feature-name prefix (``[goal_pos]``): a task's goal that no camera shows. ManiSkill hides
            PickCube's goal marker from its cameras, and its own RGB baselines keep ``goal_pos`` in the state.
            ``env_state_index`` (the kept features' positions) is filled from the dataset's names.
        vision_backbone: camera trunk (``policies/vision_trunks.py``): ``resnet18`` (the paper's) or
            ``plain_conv`` (ManiSkill's RGB-baseline CNN, about 10x cheaper on a CPU at 64x64).
        dedup_frames: encode each distinct camera frame of a batch once (exact: same loss and gradients; a
            query window padded at an episode start repeats a frame). Off only to measure its effect.
        channels_last: feed camera frames to the trunk in channels-last memory layout (whether it is
            faster depends on the machine: ``benchmarks/camera_step.py``).
        pretrained_backbone_weights: path to a local ``state_dict`` file of the trunk (``.pt``/``.pth`` or
            ``.safetensors``) or None (trained from scratch). Never downloaded.
        image_feature_dim: per-camera feature width after the backbone's projection.
        state_hidden_dim: hidden width of the MLP that embeds the concatenated state vectors.
        backbone_group_norm: GroupNorm instead of BatchNorm in the ResNet (trained from scratch, small batches).
        tokenizer: action tokenizer config (``--policy.tokenizer.type=histat|lipvq|vq|lfq|fast|bin|mlp``);
            ``tokenizer.action_dim`` is set from the dataset's action feature.
        detach_action_tokens: stop gradients from the policy loss into the tokenizer (LipVQ-VAE / the
            paper's code: the tokenizer is trained by its own losses only). Applies to the VQ family
            (histat, lipvq, vq, lfq). ``mlp`` (ICRT's action encoder), ``bin`` and ``fast`` have no loss that
            trains their embeddings (the policy loss does), so for them it is forced to False.
        tokenizer_lr, tokenizer_weight_decay: the tokenizer's own AdamW param group (LipVQ-VAE: 1e-3/1e-4).
        action_proj_hidden_dim: hidden width of the MLP from the tokenizer's embedding to an action token.
        head_hidden_dim: hidden width of the MLP head from a decoder state to an action chunk.
        object_pointer_groups: groups of alike objects in ``observation.environment_state``, each a
            comma-separated list of object names as they appear in the feature names (CubeToZone:
            ``'["red_cube,green_cube,blue_cube","yellow_zone,purple_zone,white_zone"]'``). Per group the head
            points at one member (a softmax from the decoder state) and reads that member's features
            (``policies/object_pointer.py``: why). Empty = off (the default; single-object tasks need none).
        object_pointer_index: the groups resolved to input indices, filled from the dataset's feature names
            when training starts and saved with the checkpoint; not set by hand.
        object_pointer_label_weight: weight of the pointer's training cross-entropy against the objects the
            episode's task text names (``policies/object_pointer.py``: the action loss alone does not teach it
            to point); 0 = trained by the action loss only. 0.1 because at 1.0 the pointer learns no faster
            and the action loss lags (evidence: docs/in_context.md).
        object_pointer_source: where the pick comes from: ``"decoder"`` (a linear map of the decoder state) or
            ``"prompt"`` (each member scored from its own features in the prompt's frames by a network shared
            across the group's members, so a held-out combination of members is picked like a trained one;
            needs ``use_prompt``). ``policies/object_pointer.py``: why each (evidence: docs/in_context.md).
        use_prompt: False gives the BC-Transformer baseline (no prompt, same code path).
        max_prompt_steps, prompt_subsample: cap on prompt length; longer prompts are subsampled uniformly
            over the whole episode (``'uniform'``, keeps first and last frames) or cut to the first
            ``max_prompt_steps`` frames (``'truncate'``).
        allow_same_episode_prompt: a task with a single episode raises an error unless this is True, in
            which case that episode prompts itself (with a warning).
        prompt_dataset_repo_id / prompt_dataset_root: LeRobotDataset the pre-processor draws training prompts
            from (filled with the training dataset automatically). At inference (``lerobot-eval
            --policy.path=CKPT``) set to another local LeRobotDataset, the prompts come from it
            (``ICRTHistatPolicy.use_prompts``) instead of the checkpoint's own, e.g. demonstrations of a task
            the checkpoint never saw; a folder that is not a LeRobotDataset is an error.
        prompt_task: task text whose demonstration prompts the policy, instead of the observation's task text.
        prompt_episode: force this episode index as the prompt (must belong to the task).
        prompt_sampling: ``'first'`` = lowest episode index of the task; ``'random'`` = a seeded draw per
            ``reset()``.
        queries_per_prompt: training query windows (of one task) that share one prompt.
        prompt_library_episodes_per_task: demonstrations per task the checkpoint keeps for inference (in the
            pre-processor's state), so ``lerobot-eval --policy.path=...`` needs no dataset on disk.
        seed: seed of the prompt sampler (each training process derives its own stream from seed + rank).
        ema_decay: moving average of the weights used for inference (0 = off); lerobot-train updates it
            after every optimizer step.
        temporal_ensemble_coeff: ``None`` = plain chunk queue (the next action of the newest chunk).
            Otherwise the action executed at time t is the weighted mean of all stored chunks' predictions
            for t with weights ``exp(-coeff * i)``, ``i = 0`` for the OLDEST prediction (ACT's convention),
            also with ``n_action_steps > 1``. ICRT weights newer predictions more (``exp(0.05 i)`` over its
            queue, oldest first), which is ``coeff = -0.05`` here.
        snap_binary_actions: the post-processor snaps every action dimension that takes only two values in
            the training data (an open/close gripper command, found from the dataset statistics) to the
            nearer of the two (``policies/binary_actions.py``): a chunk average of +0.3 where the
            demonstrations open to +1 would open a position-controlled gripper only part way.
        optimizer_lr, optimizer_weight_decay, optimizer_grad_clip_norm: AdamW (PyTorch's fused kernel,
            ``policies/optim.py``) learning rate, weight decay (matrices and embedding tables; not norms and
            biases) and gradient-norm clip.
        use_scheduler, scheduler_warmup_steps, scheduler_decay_steps: cosine decay to a tenth of the lr
            after a linear warm-up (LeRobot's ``CosineDecayWithWarmupSchedulerConfig``; None = 100k steps,
            and LeRobot scales warm-up and decay down to ``--steps`` when the run is shorter).
    """

    # Input / output structure.
    n_obs_steps: int = 1
    n_query_steps: int = 16
    chunk_size: int = 8
    n_action_steps: int = 4

    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=normalize_every_input)

    # Decoder.
    d_model: int = 256
    n_layers: int = 4
    n_heads: int = 4
    ffn_hidden: int | None = None
    dropout: float = 0.0
    max_seq_len: int | None = None

    # Observation encoder.
    state_noise_std: float = 0.0
    use_env_state: bool = True
    env_state_kept: list[str] = field(default_factory=list)
    env_state_index: list[int] | None = None
    vision_backbone: str = "resnet18"
    dedup_frames: bool = True
    channels_last: bool = False
    pretrained_backbone_weights: str | None = None
    image_feature_dim: int = 128
    state_hidden_dim: int = 256
    backbone_group_norm: bool = True

    # Action tokens.
    tokenizer: TokenizerConfig = field(default_factory=default_tokenizer)
    detach_action_tokens: bool = True
    tokenizer_lr: float = 1e-3
    tokenizer_weight_decay: float = 1e-4
    action_proj_hidden_dim: int = 256
    head_hidden_dim: int = 256
    object_pointer_groups: list[str] = field(default_factory=list)
    object_pointer_index: list[list[list[int]]] | None = None
    object_pointer_label_weight: float = 0.1
    object_pointer_source: str = "decoder"

    # Observation tokens (policies/entity_tokens.py).
    observation_tokens: str = "step"
    entity_chunk_size: int = 8
    prompt_memory: bool = False
    entity_pointer: bool = False
    entity_pointer_per_step: bool = False
    entity_pointer_heads: int = 1
    entity_layout: dict | None = None
    feature_names: dict | None = None

    # Prompts.
    use_prompt: bool = True
    max_prompt_steps: int = 48
    prompt_subsample: str = "uniform"
    allow_same_episode_prompt: bool = False
    prompt_dataset_repo_id: str | None = None
    prompt_dataset_root: str | None = None
    prompt_task: str | None = None
    prompt_episode: int | None = None
    prompt_sampling: str = "first"
    queries_per_prompt: int = 8
    prompt_library_episodes_per_task: int = 4
    seed: int = 1000

    # Moving average of the weights for inference.
    ema_decay: float = 0.0

    # Inference.
    temporal_ensemble_coeff: float | None = -0.05
    snap_binary_actions: bool = False

    # Training preset.
    optimizer_lr: float = 3e-4
    optimizer_weight_decay: float = 1e-4
    optimizer_grad_clip_norm: float = 10.0
    scheduler_warmup_steps: int = 500
    scheduler_decay_steps: int | None = None
    use_scheduler: bool = True

    def __post_init__(self):
        super().__post_init__()
        if self.n_obs_steps != 1:
            _invalid(f"icrt_histat uses one observation per token; got n_obs_steps={self.n_obs_steps}")
        if not 0.0 <= self.ema_decay < 1.0:
            _invalid(f"--policy.ema_decay must be in [0, 1), got {self.ema_decay}")
        for name in ("n_query_steps", "chunk_size", "n_action_steps", "max_prompt_steps", "max_seq_len",
                     "queries_per_prompt", "prompt_library_episodes_per_task", "entity_chunk_size",
                     "entity_pointer_heads"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                _invalid(f"--policy.{name} must be >= 1, got {getattr(self, name)}")
        if self.n_action_steps > self.chunk_size:
            _invalid(
                f"--policy.n_action_steps={self.n_action_steps} exceeds --policy.chunk_size={self.chunk_size}; "
                "a chunk cannot supply more actions than it predicts"
            )
        if self.prompt_subsample not in ("uniform", "truncate"):
            _invalid(f"--policy.prompt_subsample must be 'uniform' or 'truncate', got {self.prompt_subsample!r}")
        if self.prompt_sampling not in ("first", "random"):
            _invalid(f"--policy.prompt_sampling must be 'first' or 'random', got {self.prompt_sampling!r}")
        if not self.use_prompt:
            asked = [f"--policy.{n}={getattr(self, n)}" for n, default in
                     (("prompt_task", None), ("prompt_episode", None), ("prompt_sampling", "first"))
                     if getattr(self, n) != default]
            if asked:
                _invalid(f"{', '.join(asked)} cannot be honoured with --policy.use_prompt=false (the BC-Transformer "
                         "baseline reads no prompt); drop them, or use a policy trained with prompts")
        if self.vision_backbone not in VISION_BACKBONES:
            _invalid(f"--policy.vision_backbone must be one of {', '.join(VISION_BACKBONES)}, "
                     f"got {self.vision_backbone!r}")
        if self.observation_tokens not in OBSERVATION_TOKENS:
            _invalid(f"--policy.observation_tokens must be one of {', '.join(OBSERVATION_TOKENS)}, "
                     f"got {self.observation_tokens!r}")
        if self.prompt_memory and (self.observation_tokens != "entities" or not self.use_prompt):
            _invalid("--policy.prompt_memory=true summarises the prompt per observation token, so it needs "
                     "--policy.observation_tokens=entities and --policy.use_prompt=true; got observation_tokens="
                     f"{self.observation_tokens!r}, use_prompt={self.use_prompt}")
        if self.entity_pointer and not self.prompt_memory:
            _invalid("--policy.entity_pointer=true picks from the prompt's memory per entity: add "
                     "--policy.prompt_memory=true (with --policy.observation_tokens=entities)")
        changed = [f"--policy.{n}={getattr(self, n)}" for n, default in
                   (("entity_pointer_per_step", False), ("entity_pointer_heads", 1)) if getattr(self, n) != default]
        if changed and not self.entity_pointer:
            _invalid(f"{', '.join(changed)} configure the entity pointer: add --policy.entity_pointer=true "
                     "(with --policy.prompt_memory=true and --policy.observation_tokens=entities), or drop them")
        if self.entity_pointer and self.object_pointer_groups:
            _invalid("--policy.entity_pointer=true finds its groups from the feature names; drop "
                     "--policy.object_pointer_groups (the declared pointer), or the entity pointer")
        # With entity tokens the tokens per step depend on the dataset: the model checks when it is built.
        need = 2 * ((self.max_prompt_steps if self.use_prompt else 0) + self.n_query_steps)
        if self.max_seq_len is not None and self.observation_tokens == "step" and need > self.max_seq_len:
            _invalid(
                f"a training sequence has up to 2 * (max_prompt_steps + n_query_steps) = {need} tokens but "
                f"max_seq_len={self.max_seq_len}; raise --policy.max_seq_len or lower --policy.max_prompt_steps"
            )
        if self.object_pointer_source not in POINTER_SOURCES:
            _invalid(f"--policy.object_pointer_source must be one of {', '.join(POINTER_SOURCES)}, "
                     f"got {self.object_pointer_source!r}")
        if self.object_pointer_groups and self.object_pointer_source == "prompt" and not self.use_prompt:
            _invalid("--policy.object_pointer_source=prompt picks from the prompt, and --policy.use_prompt=false "
                     "gives none: use --policy.object_pointer_source=decoder for a policy without prompts")
        if self.object_pointer_label_weight < 0:
            _invalid(f"--policy.object_pointer_label_weight must be >= 0, got {self.object_pointer_label_weight}")
        check_tokenizer_options(self)

    # -- LeRobot hooks ------------------------------------------------------------------------------
    def get_optimizer_preset(self) -> FusedAdamWConfig:
        return FusedAdamWConfig(
            lr=self.optimizer_lr,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig | None:
        # Cosine decay to a tenth of the peak (--policy.use_scheduler=false: a constant lr). The scheduler
        # scales every param group's own lr, so the tokenizer group keeps its ratio to the policy lr.
        if not self.use_scheduler:
            return None
        return CosineDecayWithWarmupSchedulerConfig(
            peak_lr=self.optimizer_lr,
            decay_lr=self.optimizer_lr * 0.1,
            num_warmup_steps=self.scheduler_warmup_steps,
            num_decay_steps=self.scheduler_decay_steps or 100_000,
        )

    def validate_features(self) -> None:
        leave_out_env_state(self)
        if self.object_pointer_groups and not self.use_env_state:
            raise ValueError("--policy.object_pointer_groups points at objects of observation.environment_state, "
                             "which --policy.use_env_state=false leaves out; drop one of the two")
        if self.action_feature is None or len(self.action_feature.shape) != 1:
            raise ValueError(
                "icrt_histat needs a 1-D 'action' output feature; the dataset has "
                f"{self.output_features!r}"
            )
        if self.robot_state_feature is None and self.env_state_feature is None and not self.image_features:
            raise ValueError(
                "icrt_histat needs at least one of 'observation.state', 'observation.environment_state' or "
                f"an 'observation.images.*' camera among the inputs; got {list(self.input_features or {})}"
            )
        for key, ft in self.image_features.items():
            if len(ft.shape) != 3 or ft.shape[0] not in (1, 3, 4):
                raise ValueError(
                    f"camera {key!r} has shape {tuple(ft.shape)}; expected (C, H, W) with C = 1 (depth), "
                    "3 (RGB) or 4 (RGB-D)"
                )
        sync_tokenizer_action_dim(self)
        for ft_type in (FeatureType.STATE, FeatureType.ACTION):
            if ft_type.value not in {str(k.value if hasattr(k, "value") else k) for k in self.normalization_mapping}:
                logger.warning("normalization_mapping has no entry for %s: it stays unnormalised", ft_type.value)

    @property
    def action_token_history(self) -> int:
        """L - 1: past actions an action token needs besides its own (tokenizers with ``min_seq_len = L``
        embed whole chunks; the policy gives step t the chunk ENDING at t). 0 for per-action tokenizers."""
        return self.tokenizer.min_seq_len - 1

    @property
    def observation_delta_indices(self) -> list[int]:
        return list(range(-(self.n_query_steps - 1), 1))

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(-(self.n_query_steps - 1) - self.action_token_history, self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None
