"""ICRT in-context policy (Fu et al. 2024) with a pluggable action tokenizer (HiST-AT by default).

Two layers, as LeRobot's ``ACTPolicy`` over ``ACT``:

- :class:`ICRT` (a plain ``nn.Module``) maps tokens to action chunks: observation tokens (state MLP +
  ResNet-18 per camera), action tokens (the tokenizer's per-action embedding through an MLP), a causal
  LLaMA-style decoder over ``[o_p1, a_p1, ..., o_pM, a_pM, o_q1, a_q1, ..., o_qN]`` and an MLP head that
  predicts the next ``chunk_size`` actions at every query observation token.
- :class:`ICRTHistatPolicy` is what LeRobot trains and evaluates: the loss and the optimizer groups; it
  hands prompts to :class:`~.prompts.PromptSource` (which demonstration each environment reads, from the
  checkpoint or a user's dataset) and rollouts to :class:`~.rollout.ICRTRollout` (the context window, the
  steps waiting for the next chunk, temporal ensemble or chunk queue).

Data path. The pre-processor (``processor_icrt_histat.py``) adds the prompt demonstrations and the action
timestamps to every batch and normalises them like every other feature, so the policy holds no statistics
and ``forward`` does no I/O. A training batch holds ``B`` query windows of ``n_query_steps`` steps ENDING at
the sampled frame (earlier frames padded at an episode start) and ``G <= B`` prompts; query ``b`` reads
prompt ``prompt_index[b]``, computed once for all the queries that share it. A rollout shows the model the
same thing: the prompt, then at most the last ``n_query_steps`` steps.

Chunk tokenizers (``min_seq_len = L > 1``, FAST) embed the chunk STARTING at a position; to keep the query
causal the token of step t is the chunk of the L actions ENDING at t (L-1 past actions come with the
window; before an episode start the first action is repeated, as LeRobot pads).
"""

from __future__ import annotations

import copy
import logging
import os
from typing import Any

import torch
from torch import Tensor, nn

from lerobot.policies.pretrained import PreTrainedPolicy

from lerobot_histat.policies.ema import ema_update
from lerobot_histat.policies.icrt_histat.card import ICRT_HISTAT_CARD
from lerobot_histat.policies.icrt_histat.configuration_icrt_histat import (
    ACTION,
    OBS_ENV_STATE,
    OBS_STATE,
    ICRTHistatConfig,
)
from lerobot_histat.policies.icrt_histat.processor_icrt_histat import ACTION_TIMESTAMPS, PROMPT_INDEX
from lerobot_histat.policies.icrt_histat.prompts import PromptLibrary, PromptSource, split_prompt
from lerobot_histat.policies.icrt_histat.rollout import (
    ChunkEnsembler, ICRTRollout, PromptReadout, interleave, predict_chunk,
)
from lerobot_histat.policies.config_utils import check_config_class, check_dataset_features, resolve_env_state_kept
from lerobot_histat.policies.model_card import build_model_card
from lerobot_histat.policies.object_pointer import EXTERNAL_SOURCE, ObjectPointer, resolve_groups, task_labels
from lerobot_histat.policies.entity_tokens import (
    EntityLayout, EntityTokenEncoder, PromptMemory, StepPointerScore, alike_groups, find_entities,
)
from lerobot_histat.policies.observation_checks import check_observation
from lerobot_histat.policies.observation_encoder import ObservationEncoder, mlp
from lerobot_histat.policies.vision_trunks import make_trunk
from lerobot_histat.policies.tokenizer_setup import fit_if_needed, with_tokenizer_group
from lerobot_histat.policies.transformer import CausalDecoder, DecoderConfig, RolloutContext
from lerobot_histat.tokenizers.base import TokenizerOutput, make_tokenizer

logger = logging.getLogger(__name__)
__all__ = ["ICRT", "ICRTHistatPolicy", "ChunkEnsembler", "interleave"]  # the last two re-exported from .rollout


def positions(valid: Tensor, start: Tensor | None = None) -> Tensor:
    """Position ids counting only valid tokens (a pad gets its predecessor's id), from ``start (B,)``."""
    pos = (valid.long().cumsum(1) - 1).clamp(min=0)
    return pos if start is None else pos + start[:, None]


def env_state_dim(config: ICRTHistatConfig) -> int:
    """How many features of ``observation.environment_state`` the model reads (all, or the kept ones)."""
    if config.env_state_kept and config.env_state_index is None:
        raise ValueError(
            f"--policy.env_state_kept={config.env_state_kept} was never resolved to feature positions "
            "(config.env_state_index); build the policy with the dataset's metadata (lerobot-train does: "
            "ICRTHistatPolicy(config, dataset_meta=...))")
    if config.env_state_index is not None:
        return len(config.env_state_index)
    return config.input_features[OBS_ENV_STATE].shape[0]


def make_observation_encoder(config: ICRTHistatConfig, state_keys: list[str], image_keys: list[str]) -> nn.Module:
    """``--policy.observation_tokens``: ``"step"`` (one token per step: an MLP over the whole state, ResNet
    features pooled) or ``"entities"`` (a set of tokens per step: ``policies/entity_tokens.py``)."""
    if config.observation_tokens == "step":
        return ObservationEncoder(
            {k: env_state_dim(config) if k == OBS_ENV_STATE else config.input_features[k].shape[0]
             for k in state_keys},
            {k: tuple(config.input_features[k].shape) for k in image_keys},
            config.d_model, config.state_hidden_dim, config.image_feature_dim, config.backbone_group_norm,
            config.pretrained_backbone_weights, config.vision_backbone, config.dedup_frames, config.channels_last,
        )
    layout = None
    if OBS_ENV_STATE in state_keys:
        if config.entity_layout is None:
            # No dataset names reached the config (a policy built without dataset_meta): the same rule on no
            # names, which says what it chose.
            config.entity_layout = find_entities(None, env_state_dim(config), config.entity_chunk_size).to_config()
        layout = EntityLayout.from_config(config.entity_layout)
    robot = OBS_STATE if OBS_STATE in state_keys else None
    return EntityTokenEncoder(
        OBS_ENV_STATE if layout is not None else None, layout, robot,
        config.input_features[OBS_STATE].shape[0] if robot else 0,
        {k: tuple(config.input_features[k].shape) for k in image_keys}, config.d_model, config.state_hidden_dim,
        trunk_factory=lambda c: make_trunk(config.vision_backbone, c, config.backbone_group_norm,
                                           config.pretrained_backbone_weights),
        dedup_frames=config.dedup_frames, channels_last=config.channels_last,
    )


class ICRT(nn.Module):
    """Observation/action tokens -> causal decoder -> action chunks (see the module docstring)."""

    def __init__(self, config: ICRTHistatConfig):
        super().__init__()
        self.config = config
        self.state_keys = [k for k in (OBS_STATE, OBS_ENV_STATE) if k in config.input_features]
        self.image_keys = sorted(config.image_features)
        self.action_dim = config.action_feature.shape[0]
        self.chunk_len = config.tokenizer.min_seq_len  # L
        self.obs_encoder = make_observation_encoder(config, self.state_keys, self.image_keys)
        index = config.env_state_index if OBS_ENV_STATE in self.state_keys else None
        self.register_buffer("env_state_index", None if index is None else torch.tensor(index, dtype=torch.long),
                             persistent=False)  # in the config already
        # Tokens per step: the observation's (1, or one per entity / camera cell) and the action's.
        self.obs_tokens = getattr(self.obs_encoder, "tokens_per_step", 1)
        self.tokens_per_step = self.obs_tokens + 1
        need = self.tokens_per_step * ((config.max_prompt_steps if config.use_prompt else 0) + config.n_query_steps)
        if config.max_seq_len is None:
            config.max_seq_len = max(need, 256)  # saved with the checkpoint (256: the earlier fixed default)
        elif need > config.max_seq_len:
            raise ValueError(
                f"a training sequence has up to {self.tokens_per_step} tokens per step x (max_prompt_steps + "
                f"n_query_steps) = {need} tokens but max_seq_len={config.max_seq_len}; raise --policy.max_seq_len "
                "(or leave it unset: it is then sized to fit) or lower --policy.max_prompt_steps")
        self.tokenizer = make_tokenizer(config.tokenizer)
        self.action_proj = mlp(self.tokenizer.embedding_dim, config.action_proj_hidden_dim, config.d_model)
        self.decoder = CausalDecoder(DecoderConfig(
            d_model=config.d_model, n_layers=config.n_layers, n_heads=config.n_heads,
            ffn_hidden=config.ffn_hidden, dropout=config.dropout, max_seq_len=config.max_seq_len,
        ))
        self.pointer = None
        if config.object_pointer_groups:
            if config.object_pointer_index is None:
                raise ValueError(
                    "--policy.object_pointer_groups is set but the groups were never resolved to feature indices "
                    "(config.object_pointer_index); build the policy with the dataset's metadata (lerobot-train "
                    "does: ICRTHistatPolicy(config, dataset_meta=...))")
            # a prompt frame's context for the prompt-sourced pick: the robot's state and the action taken
            self.pointer_context_keys = [k for k in (OBS_STATE,) if k in self.state_keys] + [ACTION]
            context_dim = sum(config.input_features[k].shape[0] for k in self.pointer_context_keys[:-1]) + self.action_dim
            self.pointer = ObjectPointer(config.d_model, config.object_pointer_index, config.object_pointer_source,
                                         context_dim)
        self.prompt_memory = PromptMemory(config.d_model, config.state_hidden_dim) if config.prompt_memory else None
        self.n_entity_groups = 0  # the entity pointer's groups (positions in the layout: buffers slots_<g>)
        if config.entity_pointer:
            layout = EntityLayout.from_config(config.entity_layout)
            groups = alike_groups(layout)
            if not groups:
                raise ValueError(f"--policy.entity_pointer=true found no kind of two or more alike entities in "
                                 f"observation.environment_state ({layout.describe()}); there is nothing to pick "
                                 "from: drop --policy.entity_pointer")
            kept = config.env_state_index  # the layout indexes the kept features (--policy.env_state_kept)
            features = [[[kept[i] if kept else i for i in layout.entities[j].index] for j in g] for g in groups]
            # each pick (``entity_pointer_heads`` per kind) reads one member's features, its own scores
            self.pick_group = [g for g in range(len(groups)) for _ in range(config.entity_pointer_heads)]
            self.pointer = ObjectPointer(config.d_model, [features[g] for g in self.pick_group], EXTERNAL_SOURCE)
            self.n_entity_groups = len(groups)
            for g, slots in enumerate(groups):
                self.register_buffer(f"slots_{g}", torch.tensor(slots, dtype=torch.long), persistent=False)
            self.pointer_score = nn.ModuleList(
                StepPointerScore(config.d_model) if config.entity_pointer_per_step else nn.Linear(config.d_model, 1)
                for _ in self.pick_group)
        self.head = mlp(config.d_model, config.head_hidden_dim, config.chunk_size * self.action_dim)

    # -- tokens --------------------------------------------------------------------------------------
    def check_inputs(self, obs: dict[str, Tensor], lead: int) -> tuple[int, ...]:
        """The observation's shapes as the dataset has them (before ``env_state_kept`` selects features);
        returns the leading shape."""
        return check_observation({k: tuple(self.config.input_features[k].shape) for k in self.obs_encoder.keys},
                                 obs, lead=lead)

    def observation_tokens(self, obs: dict[str, Tensor], lead: int = 2, memory: Tensor | None = None) -> Tensor:
        """Observations ``{key: (*lead, ...)}`` -> tokens ``(*lead, obs_tokens, D)``; ``memory (B, obs_tokens - 1,
        D)``: the prompt's summary per slot (:class:`PromptMemory`), added to every step's slots but the robot's."""
        obs = {k: obs[k] for k in self.obs_encoder.keys}
        if self.env_state_index is not None:  # --policy.env_state_kept: only those features are read
            obs[OBS_ENV_STATE] = obs[OBS_ENV_STATE].index_select(-1, self.env_state_index)
        if self.training and self.config.state_noise_std > 0:
            # Robustness to the small state deviations a policy's own rollouts produce (noise in normalised
            # units on proprioception / object state; cameras untouched).
            for k in self.state_keys:
                obs[k] = obs[k] + self.config.state_noise_std * torch.randn_like(obs[k])
        tokens = self.obs_encoder(obs, lead=lead)
        tokens = tokens if tokens.ndim == lead + 2 else tokens.unsqueeze(-2)
        if memory is not None:
            B, K = memory.shape[0], memory.shape[1]
            mem = memory.reshape(B, *([1] * (lead - 1)), K, memory.shape[-1])
            tokens = torch.cat([tokens[..., :K, :] + mem, tokens[..., K:, :]], dim=-2)
        return tokens

    def action_tokens(self, actions: Tensor, n: int, timestamps: Tensor | None = None,
                      is_pad: Tensor | None = None, with_losses: bool = True
                      ) -> tuple[Tensor, TokenizerOutput | None]:
        """Tokens ``(B, n, d_model)`` of steps whose L-1 predecessors lead ``actions (B, L-1+n', A)``, and the
        tokenizer's output (losses) when ``with_losses``."""
        if with_losses:
            out = self.tokenizer(actions, timestamps, is_pad)
            emb = out.embeddings[:, :n]
        else:
            out, emb = None, self.tokenizer.encode(actions, timestamps)[:, :n]
        if self.config.detach_action_tokens:
            emb = emb.detach()
        return self.action_proj(emb), out

    def with_history(self, x: Tensor) -> Tensor:
        """Prepend L-1 copies of the first step (LeRobot's padding before an episode start)."""
        L = self.chunk_len
        return torch.cat([x[:, :1].expand(-1, L - 1, *x.shape[2:]), x], dim=1) if L > 1 else x

    def prompt_tokens(self, prompt: dict[str, Tensor], with_losses: bool = True
                      ) -> tuple[Tensor, Tensor, TokenizerOutput | None, PromptReadout]:
        """Normalised prompt features ``(G, M, ...)`` (+ ``timestamps``, ``is_pad``) -> tokens ``(G, 2M, D)``,
        their validity ``(G, 2M)``, the tokenizer output, and what the queries read from the prompt besides the
        decoder's cache (:class:`~.rollout.PromptReadout`)."""
        pad = prompt["is_pad"]
        obs = self.observation_tokens(prompt)
        act, out = self.action_tokens(self.with_history(prompt[ACTION]), pad.shape[1],
                                      self.with_history(prompt["timestamps"]), self.with_history(pad), with_losses)
        memory = self.prompt_memory(obs, act, ~pad) if self.prompt_memory is not None else None
        readout = PromptReadout(self.pointer_logits(prompt, memory), memory)
        return interleave(obs, act), (~pad).repeat_interleave(self.tokens_per_step, dim=1), out, readout

    # -- decoder -------------------------------------------------------------------------------------
    def forward(self, query: Tensor, query_valid: Tensor, prompt: Tensor | None = None,
                prompt_valid: Tensor | None = None, prompt_index: Tensor | None = None) -> Tensor:
        """Decoder states ``(B, Tq, D)`` of the query tokens ``(B, Tq, D)``.

        ``prompt (G, P, D)`` is encoded once and read by query ``b`` as row ``prompt_index[b]`` (default: row
        b). Queries attend to their prompt's valid tokens and causally to themselves.
        """
        if prompt is None:
            return self.decoder(query, positions(query_valid), query_valid)
        cache = self.decoder.new_cache()
        self.decoder(prompt, positions(prompt_valid), prompt_valid, cache=cache)
        start = prompt_valid.long().sum(1)
        if prompt_index is not None:
            cache, start = cache.gather(prompt_index), start[prompt_index]
        return self.decoder(query, positions(query_valid, start), query_valid, cache=cache)

    def pointer_logits(self, prompt: dict[str, Tensor] | None, memory: Tensor | None = None) -> list[Tensor] | None:
        """The object pointer's per-group logits ``(G, members)`` from normalised prompts (``prompt_tokens``'
        input), for a pointer that picks from the prompt; None otherwise. The entity pointer scores each
        member from its :class:`PromptMemory` ``memory (G, slots, D)``; one that picks at every step
        (``entity_pointer_per_step``) has no per-prompt logits: :meth:`step_pointer_logits`."""
        if self.n_entity_groups:
            if self.config.entity_pointer_per_step:
                return None
            return [score(memory[:, getattr(self, f"slots_{g}")]).squeeze(-1)
                    for g, score in zip(self.pick_group, self.pointer_score, strict=True)]
        if self.pointer is None or prompt is None:
            return None
        return self.pointer.prompt_logits(prompt, self.pointer_context_keys)

    def step_pointer_logits(self, h: Tensor, readout: PromptReadout | None) -> list[Tensor] | None:
        """The object pointer's per-pick logits at decoder states ``h (B, ..., D)``: the prompt's
        (``readout.pointer_logits``), or, for an entity pointer that picks at every step, each member's score
        from ``h`` and its prompt memory ``(B, ..., members)``."""
        if not (self.n_entity_groups and self.config.entity_pointer_per_step):
            return None if readout is None else readout.pointer_logits
        if readout is None or readout.memory is None:
            raise ValueError("the entity pointer picks from the prompt's memory: pass the prompt's readout "
                             "(ICRT.prompt_tokens) to ICRT.chunks")
        return [score(readout.memory[:, getattr(self, f"slots_{g}")], h)
                for g, score in zip(self.pick_group, self.pointer_score, strict=True)]

    def chunks(self, h: Tensor, obs: dict[str, Tensor] | None = None, readout: PromptReadout | None = None
               ) -> Tensor:
        """Decoder states ``(..., D)`` at observation tokens -> action chunks ``(..., chunk_size, A)``; ``obs``:
        the (normalised) observations of those tokens, same leading shape, which the object pointer reads;
        ``readout``: per sample, what its prompt gives besides its tokens (:meth:`prompt_tokens`), which a
        prompt-sourced pointer picks from."""
        if self.pointer is not None:
            if obs is None or OBS_ENV_STATE not in obs:
                raise ValueError("the object pointer reads observation.environment_state of each query step; "
                                 "pass the step's observations to ICRT.chunks")
            h = self.pointer(h, obs[OBS_ENV_STATE], self.step_pointer_logits(h, readout))
        return self.head(h).unflatten(-1, (self.config.chunk_size, self.action_dim))


def refuse_old_layout(pretrained_name_or_path) -> None:
    """Checkpoints of lerobot-histat 0.1 kept their own statistics (``stats_*`` tensors): a clear error."""
    path = os.path.join(str(pretrained_name_or_path), "model.safetensors")
    if not os.path.isfile(path):
        return
    from safetensors import safe_open

    with safe_open(path, "pt") as f:
        old = [k for k in f.keys() if k.startswith("stats_")]
    if old:
        raise ValueError(
            f"{pretrained_name_or_path} is an icrt_histat checkpoint of lerobot-histat 0.1 (the policy kept its own "
            "normalisation statistics and read prompts from disk; weights are not under 'model.'). This version "
            "keeps statistics and prompts in the pre-processor: retrain it with lerobot-train (same options), or "
            "evaluate it with lerobot-histat 0.1."
        )


def weighted_tokenizer_losses(outs: list[tuple[TokenizerOutput, float]]) -> tuple[Tensor, dict[str, float]]:
    """The tokenizer's loss averaged over its calls (query, prompt) weighted by their real steps, and its
    losses and metrics averaged the same way (``tok_<name>``)."""
    wsum = sum(w for _, w in outs) or 1.0
    loss = sum(o.loss * (w / wsum) for o, w in outs)
    info: dict[str, float] = {"tokenizer_loss": float(loss.detach())}
    for o, w in outs:
        for name, v in [*o.losses.items(), *o.metrics.items()]:
            info[f"tok_{name}"] = info.get(f"tok_{name}", 0.0) + float(v.detach() if isinstance(v, Tensor) else v) * w / wsum
    return loss, info


class ICRTHistatPolicy(PreTrainedPolicy):
    """What LeRobot trains and evaluates: the loss, and delegation to the model (:class:`ICRT`), the prompts
    (:class:`~.prompts.PromptSource`) and the rollout (:class:`~.rollout.ICRTRollout`)."""

    config_class = ICRTHistatConfig
    name = "icrt_histat"

    def __init__(self, config: ICRTHistatConfig, dataset_meta=None, dataset_stats=None, **kwargs):
        check_config_class(self, config, ICRTHistatConfig)
        super().__init__(config)
        config.validate_features()
        self.config = config
        if dataset_meta is not None:
            check_dataset_features(self.config, dataset_meta)
            # The names the checkpoint reads its inputs by: a prompt dataset whose names or order differ is refused.
            config.feature_names = {k: list(dataset_meta.features[k]["names"]) for k in (OBS_STATE, OBS_ENV_STATE)
                                    if k in config.input_features and (dataset_meta.features.get(k) or {}).get("names")}
            env_names = (dataset_meta.features.get(OBS_ENV_STATE) or {}).get("names")
            if config.env_state_kept and OBS_ENV_STATE in config.input_features:
                config.env_state_index = resolve_env_state_kept(config.env_state_kept, env_names)
                env_names = [env_names[i] for i in config.env_state_index]
                logger.info("%s: the policy reads only %s (--policy.env_state_kept)", OBS_ENV_STATE, env_names)
            if config.observation_tokens == "entities" and OBS_ENV_STATE in config.input_features:
                layout = find_entities(env_names, env_state_dim(config), config.entity_chunk_size)
                config.entity_layout = layout.to_config()
                logger.info("observation tokens of %s: %s", OBS_ENV_STATE, layout.describe())
            if config.object_pointer_groups:
                names = (dataset_meta.features.get(OBS_ENV_STATE) or {}).get("names")
                config.object_pointer_index = resolve_groups(config.object_pointer_groups, names)
            if config.prompt_dataset_repo_id is None:
                # The pre-processor draws training prompts from here (and keeps a few for inference).
                config.prompt_dataset_repo_id = dataset_meta.repo_id
                config.prompt_dataset_root = str(dataset_meta.root)
        self.model = ICRT(config)
        fit_if_needed(self.model.tokenizer, config, dataset_meta, dataset_stats)
        # Moving average of the weights, used for inference (saved with the checkpoint).
        self.model_ema = copy.deepcopy(self.model).requires_grad_(False) if config.ema_decay > 0 else None
        self.register_buffer("ema_updates", torch.zeros((), dtype=torch.long), persistent=config.ema_decay > 0)
        self.prompts = PromptSource(config)  # not part of the state dict
        self.rollout = ICRTRollout(config)

    @property
    def inference_model(self) -> ICRT:
        """The weights rollouts use: the moving average when ``ema_decay > 0``, else the trained ones."""
        return self.model_ema if self.model_ema is not None else self.model

    def update(self) -> None:
        """After each optimizer step (lerobot-train calls it): move the EMA weights towards the new ones."""
        if self.model_ema is not None:
            ema_update(self.model_ema, self.model, int(self.ema_updates), self.config.ema_decay)
            self.ema_updates += 1

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config: ICRTHistatConfig | None = None, strict: bool = True,
                        **kwargs):
        """As LeRobot's, but strict by default (a missing weight is an error, not a random init), with a clear
        error for checkpoints of the earlier layout, and honouring the prompt options of ``config`` (the
        checkpoint's config with ``lerobot-eval --policy.*`` overrides; :meth:`PromptSource.honour_options`)."""
        refuse_old_layout(pretrained_name_or_path)
        policy = super().from_pretrained(pretrained_name_or_path, config=config, strict=strict, **kwargs)
        policy.prompts.checkpoint = (str(pretrained_name_or_path), kwargs.get("revision"))
        if config is not None:
            from lerobot.configs.policies import PreTrainedConfig

            hub = {k: kwargs[k] for k in ("revision", "cache_dir", "token", "local_files_only") if k in kwargs}
            policy.prompts.honour_options(PreTrainedConfig.from_pretrained(pretrained_name_or_path, **hub))
        return policy

    def use_prompts(self, dataset_or_root, *, repo_id: str | None = None, episodes: list[int] | None = None,
                    preprocessor=None) -> PromptLibrary:
        """Take the rollout prompts from a local LeRobotDataset of demonstrations (any, e.g. of a task the
        checkpoint never saw) instead of the ones the checkpoint carries; returns the library now in use.

        ``dataset_or_root``: an opened ``LeRobotDataset`` or its folder (None with ``repo_id``: LeRobot's local
        copy; nothing is downloaded). ``episodes``: default ``[config.prompt_episode]`` if set, else the first
        ``prompt_library_episodes_per_task`` of every task. ``preprocessor``: whose prompt normaliser applies
        (default: the checkpoint's). The features must have the checkpoint's shapes; each ``reset()`` picks a
        demonstration per environment by task text. Errors (:class:`PromptBankError`) name the fix.
        ``lerobot-eval --policy.path=CKPT --policy.prompt_dataset_root=DIR`` does the same.
        """
        library = self.prompts.use_dataset(dataset_or_root, repo_id=repo_id, episodes=episodes,
                                           preprocessor=preprocessor)
        self.reset()
        return library

    @property
    def prompt_library(self) -> PromptLibrary | None:
        """The prompts given with :meth:`use_prompts` (None: the library the pre-processor attaches is used)."""
        return self.prompts.library

    def choose_prompts(self, batch: dict[str, Any], n: int) -> Tensor:
        """Library rows ``(n,)`` of the prompt each environment reads (:meth:`PromptSource.choose`)."""
        return self.prompts.choose(batch, n)

    def get_optim_params(self) -> list[dict]:
        """Three AdamW groups: every parameter of 2 or more dimensions except norms (weight matrices and
        embedding tables: weight decay), norms and biases (no decay), and the tokenizer (its own lr and decay)."""
        decay, no_decay = [], []
        for name, p in self.named_parameters():
            if p.requires_grad:
                (decay if p.ndim >= 2 and "norm" not in name else no_decay).append(p)
        return with_tokenizer_group([{"params": decay}, {"params": no_decay, "weight_decay": 0.0}],
                                    self.model.tokenizer, self.config)

    def generate_model_card(self, dataset_repo_id, model_type, license, tags, cfg=None, dataset_meta=None):
        """Hub README: what the policy is, which tokenizer, which dataset (rendered offline; LeRobot's
        default card validates over HTTP and does not mention the tokenizer)."""
        return build_model_card(self.config, dataset_repo_id, ICRT_HISTAT_CARD, cfg=cfg, dataset_meta=dataset_meta,
                                license=license, tags=tags)

    # -- training ------------------------------------------------------------------------------------
    def forward(self, batch: dict[str, Any], reduction: str = "mean") -> tuple[Tensor, dict]:
        cfg, m = self.config, self.model
        L, N, C = m.chunk_len, cfg.n_query_steps, cfg.chunk_size
        actions = batch[ACTION]
        if actions.ndim != 3 or actions.shape[1] != L - 1 + N - 1 + C:
            raise ValueError(
                f"batch['action'] must have shape (B, {L - 1 + N - 1 + C}, A) (config.action_delta_indices), got "
                f"{tuple(actions.shape)}; train through lerobot-train, or build the batch with delta_timestamps "
                "from the config's observation/action delta indices and the icrt_histat pre-processor"
            )
        B, device = actions.shape[0], actions.device
        act_pad = batch.get("action_is_pad")
        if act_pad is None:
            act_pad = torch.zeros(actions.shape[:2], dtype=torch.bool, device=device)
        obs_pad = next((batch[f"{k}_is_pad"] for k in m.obs_encoder.keys if f"{k}_is_pad" in batch), None)
        q_valid = ~obs_pad if obs_pad is not None else torch.ones(B, N, dtype=torch.bool, device=device)
        ts = batch.get(ACTION_TIMESTAMPS)

        readout = PromptReadout()
        if cfg.use_prompt:
            if PROMPT_INDEX not in batch:
                raise ValueError(
                    "training with prompts needs the prompt demonstrations the icrt_histat pre-processor adds "
                    "(prompt.* keys and prompt_index): pass the batch through make_icrt_histat_pre_post_processors' "
                    "pre-processor (lerobot-train does), or set --policy.use_prompt=false"
                )
            prompt = split_prompt(batch)
            p_x, p_valid, p_out, readout = m.prompt_tokens(prompt)
            readout = readout.select(batch[PROMPT_INDEX])  # per query sample, its prompt's row

        # Query: o_1, a_1, ..., o_N (the last action token would be seen by no prediction).
        q_obs = m.observation_tokens(batch, memory=readout.memory)
        q_act, q_out = m.action_tokens(actions[:, : L - 1 + N], N, None if ts is None else ts[:, : L - 1 + N],
                                       act_pad[:, : L - 1 + N])
        query = interleave(q_obs, q_act)[:, :-1]
        query_valid = q_valid.repeat_interleave(m.tokens_per_step, dim=1)[:, :-1]
        tok_outs = [(q_out, float(q_valid.sum()))]
        if cfg.use_prompt:
            tok_outs.append((p_out, float((~prompt["is_pad"]).sum())))
            h = m(query, query_valid, p_x, p_valid, batch[PROMPT_INDEX])
        else:
            h = m(query, query_valid)
        h_obs = h[:, m.obs_tokens - 1:: m.tokens_per_step]  # at each step's last observation token (B, N, D)
        pred = m.chunks(h_obs, batch, readout)  # (B, N, C, A)

        # Targets: query step i -> actions i .. i+C-1 (after the L-1 history actions).
        tgt = actions[:, L - 1 :].unfold(1, C, 1).transpose(-1, -2)  # (B, N, C, A)
        keep = (~act_pad[:, L - 1 :].unfold(1, C, 1)) & q_valid[:, :, None]  # (B, N, C)
        err = (pred - tgt).abs().mean(-1) * keep
        per_sample = err.sum((1, 2)) / keep.sum((1, 2)).clamp(min=1)
        l1 = err.sum() / keep.sum().clamp(min=1)

        tok_loss, tok_info = weighted_tokenizer_losses(tok_outs)
        info = {"l1_loss": float(l1.detach()), **tok_info}
        if m.pointer is not None and cfg.object_pointer_groups and cfg.object_pointer_label_weight > 0:
            if "task" not in batch:
                raise ValueError("the object pointer's training loss needs each sample's task text (batch['task'], "
                                 "which LeRobotDataset provides); or set --policy.object_pointer_label_weight=0")
            tasks = [batch["task"]] if isinstance(batch["task"], str) else list(batch["task"])
            labels = task_labels(cfg.object_pointer_groups, tasks).to(device)
            ce, acc = m.pointer.label_loss(h_obs, labels, q_valid, readout.pointer_logits)
            tok_loss = tok_loss + cfg.object_pointer_label_weight * ce  # tokenizer + pointer: every auxiliary loss
            info.update(pointer_ce=float(ce.detach()), pointer_acc=acc)
        info["prompt_steps"] = tok_outs[1][1] / len(prompt["is_pad"]) if cfg.use_prompt else 0.0
        if reduction == "none":
            return per_sample + tok_loss, info
        loss = l1 + tok_loss
        info["loss"] = float(loss.detach())
        return loss, info

    # -- inference -----------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the rollout: the next ``select_action`` picks and encodes the prompt(s) again."""
        self.rollout.reset()
        self.prompts.reset()

    @property
    def context(self) -> RolloutContext | None:
        """The rollout's decoder context (prompt + the query steps it holds), or None before the first step."""
        return self.rollout.context

    def _observation(self, batch: dict[str, Any], lead: int) -> dict[str, Tensor]:
        obs = {k: batch[k] for k in self.inference_model.obs_encoder.keys if k in batch}
        self.inference_model.check_inputs(obs, lead=lead)
        return obs

    def _prompt_tokens(self, batch: dict[str, Any]):
        return lambda n, device: self.prompts.tokens(self.inference_model, batch, n, device)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Any], **kwargs) -> Tensor:
        """Stateless: the normalised chunk ``(B, chunk_size, A)`` for the LAST observation in ``batch`` (one
        step per env, or a window ``(B, T, ...)`` with the executed actions in ``batch["action"] (B, T-1, A)``;
        :func:`~.rollout.predict_chunk`). ``select_action``'s rollout state is neither read nor changed."""
        key = self.inference_model.obs_encoder.keys[0]
        windowed = batch[key].ndim == len(self.config.input_features[key].shape) + 2
        obs = self._observation(batch, lead=2 if windowed else 1)
        return predict_chunk(self.inference_model, self.config, obs, batch, windowed, self._prompt_tokens(batch))

    @torch.no_grad()
    def select_action(self, batch: dict[str, Any], **kwargs) -> Tensor:
        """One normalised action ``(B, A)`` per call: the temporal ensemble of the chunks covering this step,
        or (``temporal_ensemble_coeff=None``) the next action of the newest chunk (:class:`~.rollout.ICRTRollout`)."""
        if self.training:  # walking every module per step costs time; lerobot-eval is in eval mode already
            self.eval()
        obs = self._observation(batch, lead=1)
        return self.rollout.step(self.inference_model, obs, self._prompt_tokens(batch))
