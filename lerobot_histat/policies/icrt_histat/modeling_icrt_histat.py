"""ICRT in-context policy (Fu et al. 2024) with a pluggable action tokenizer (HiST-AT by default).

Two layers, as LeRobot's ``ACTPolicy`` over ``ACT``:

- :class:`ICRT` (a plain ``nn.Module``) maps tokens to action chunks: observation tokens (state MLP +
  ResNet-18 per camera), action tokens (the tokenizer's per-action embedding through an MLP), a causal
  LLaMA-style decoder over ``[o_p1, a_p1, ..., o_pM, a_pM, o_q1, a_q1, ..., o_qN]`` and an MLP head that
  predicts the next ``chunk_size`` actions at every query observation token.
- :class:`ICRTHistatPolicy` is what LeRobot trains and evaluates: loss assembly, optimizer groups, and the
  rollout (:class:`~lerobot_histat.policies.transformer.RolloutContext`, temporal ensemble or chunk queue).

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
from collections import deque
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from lerobot.configs.types import FeatureType
from lerobot.policies.pretrained import PreTrainedPolicy

from lerobot_histat.datasets.prompt_bank import PromptBankError
from lerobot_histat.policies.icrt_histat.card import ICRT_HISTAT_CARD
from lerobot_histat.policies.icrt_histat.configuration_icrt_histat import (
    ACTION,
    OBS_ENV_STATE,
    OBS_STATE,
    ICRTHistatConfig,
)
from lerobot_histat.policies.icrt_histat.processor_icrt_histat import ACTION_TIMESTAMPS, PROMPT, PROMPT_INDEX
from lerobot_histat.policies.icrt_histat.prompts import PromptLibrary
from lerobot_histat.policies.config_utils import check_dataset_features
from lerobot_histat.policies.model_card import build_model_card
from lerobot_histat.policies.observation_encoder import ObservationEncoder, ObservationShapeError, mlp
from lerobot_histat.policies.transformer import CausalDecoder, DecoderConfig, RolloutContext
from lerobot_histat.tokenizers.base import TokenizerOutput, make_tokenizer

logger = logging.getLogger(__name__)


def interleave(obs: Tensor, act: Tensor) -> Tensor:
    """``(B, T, D)`` observation and action tokens -> ``(B, 2T, D)`` as ``o1, a1, o2, a2, ...``."""
    B, T, D = obs.shape
    return torch.stack([obs, act], dim=2).reshape(B, 2 * T, D)


def positions(valid: Tensor, start: Tensor | None = None) -> Tensor:
    """Position ids counting only valid tokens (a pad gets its predecessor's id), from ``start (B,)``."""
    pos = (valid.long().cumsum(1) - 1).clamp(min=0)
    return pos if start is None else pos + start[:, None]


class ICRT(nn.Module):
    """Observation/action tokens -> causal decoder -> action chunks (see the module docstring)."""

    def __init__(self, config: ICRTHistatConfig):
        super().__init__()
        self.config = config
        self.state_keys = [k for k in (OBS_STATE, OBS_ENV_STATE) if k in config.input_features]
        self.image_keys = sorted(config.image_features)
        self.action_dim = config.action_feature.shape[0]
        self.chunk_len = config.tokenizer.min_seq_len  # L
        self.obs_encoder = ObservationEncoder(
            {k: config.input_features[k].shape[0] for k in self.state_keys},
            {k: tuple(config.input_features[k].shape) for k in self.image_keys},
            config.d_model, config.state_hidden_dim, config.image_feature_dim, config.backbone_group_norm,
            config.pretrained_backbone_weights,
        )
        self.tokenizer = make_tokenizer(config.tokenizer)
        self.action_proj = mlp(self.tokenizer.embedding_dim, config.action_proj_hidden_dim, config.d_model)
        self.decoder = CausalDecoder(DecoderConfig(
            d_model=config.d_model, n_layers=config.n_layers, n_heads=config.n_heads,
            ffn_hidden=config.ffn_hidden, dropout=config.dropout, max_seq_len=config.max_seq_len,
        ))
        self.head = mlp(config.d_model, config.head_hidden_dim, config.chunk_size * self.action_dim)

    # -- tokens --------------------------------------------------------------------------------------
    def observation_tokens(self, obs: dict[str, Tensor], lead: int = 2) -> Tensor:
        obs = {k: obs[k] for k in self.obs_encoder.keys}
        if self.training and self.config.state_noise_std > 0:
            # Robustness to the small state deviations a policy's own rollouts produce (noise in normalised
            # units on proprioception / object state; cameras untouched).
            for k in self.state_keys:
                obs[k] = obs[k] + self.config.state_noise_std * torch.randn_like(obs[k])
        return self.obs_encoder(obs, lead=lead)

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
                      ) -> tuple[Tensor, Tensor, TokenizerOutput | None]:
        """Normalised prompt features ``(G, M, ...)`` (+ ``timestamps``, ``is_pad``) -> tokens ``(G, 2M, D)``,
        their validity ``(G, 2M)`` and the tokenizer output."""
        pad = prompt["is_pad"]
        obs = self.observation_tokens(prompt)
        act, out = self.action_tokens(self.with_history(prompt[ACTION]), pad.shape[1],
                                      self.with_history(prompt["timestamps"]), self.with_history(pad), with_losses)
        return interleave(obs, act), (~pad).repeat_interleave(2, dim=1), out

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

    def chunks(self, h: Tensor) -> Tensor:
        """Decoder states ``(..., D)`` at observation tokens -> action chunks ``(..., chunk_size, A)``."""
        return self.head(h).unflatten(-1, (self.config.chunk_size, self.action_dim))


class ChunkEnsembler:
    """Temporal ensembling of overlapping action chunks (ACT, Zhao et al. 2023, Alg. 2), also when a new chunk
    comes only every few steps.

    The action executed at step t is the weighted mean of every stored chunk's prediction for t, with weights
    ``exp(-coeff * k)``, ``k = 0`` for the oldest of those chunks: ``coeff < 0`` favours newer chunks (ICRT),
    ``coeff = 0.01`` is ACT's default. With a chunk every step this is LeRobot's ``ACTTemporalEnsembler``
    (tested); with a chunk every ``n_action_steps`` steps the steps in between cost no network call.
    """

    def __init__(self, coeff: float, chunk_size: int):
        self.coeff, self.chunk_size = coeff, chunk_size
        self.reset()

    def reset(self) -> None:
        self.step = 0
        self.chunks: deque[tuple[int, Tensor]] = deque()  # (first step it predicts, chunk (B, C, A))

    def add(self, chunk: Tensor) -> None:
        """A chunk predicted now: actions for steps ``step .. step + chunk_size - 1``."""
        self.chunks.append((self.step, chunk))
        while self.chunks[0][0] + self.chunk_size <= self.step:
            self.chunks.popleft()

    def next_action(self) -> Tensor:
        """The ensembled action of the current step (then the step advances)."""
        preds = [c[:, self.step - s] for s, c in self.chunks if s + self.chunk_size > self.step]
        if not preds:
            raise RuntimeError("no stored chunk covers this step: n_action_steps must not exceed chunk_size")
        w = torch.exp(-self.coeff * torch.arange(len(preds), dtype=preds[0].dtype, device=preds[0].device))
        self.step += 1
        return torch.einsum("k,kba->ba", w / w.sum(), torch.stack(preds))


def split_prompt(batch: dict[str, Any]) -> dict[str, Tensor]:
    """The ``prompt.*`` entries of a batch, without the prefix."""
    return {k[len(PROMPT):]: v for k, v in batch.items() if k.startswith(PROMPT)}


class ICRTHistatPolicy(PreTrainedPolicy):
    config_class = ICRTHistatConfig
    name = "icrt_histat"

    def __init__(self, config: ICRTHistatConfig, dataset_meta=None, dataset_stats=None, **kwargs):
        if not isinstance(config, ICRTHistatConfig):
            # from_pretrained builds the config from config.json's "type" and hands it over unchecked.
            other = getattr(config, "type", "?")
            raise TypeError(
                f"ICRTHistatPolicy needs an ICRTHistatConfig (policy type 'icrt_histat'), got "
                f"{type(config).__name__} (policy type {other!r}); load that checkpoint with its own class: "
                f"lerobot.policies.factory.get_policy_class({other!r}).from_pretrained(path)"
            )
        super().__init__(config)
        config.validate_features()
        self.config = config
        if dataset_meta is not None:
            check_dataset_features(self.config, dataset_meta)
            if config.prompt_dataset_repo_id is None:
                # The pre-processor draws training prompts from here (and keeps a few for inference).
                config.prompt_dataset_repo_id = dataset_meta.repo_id
                config.prompt_dataset_root = str(dataset_meta.root)
        self.model = ICRT(config)
        if self.model.tokenizer.requires_fit and not self.model.tokenizer.is_fitted and dataset_meta is not None:
            self._fit_tokenizer(dataset_meta, dataset_stats if dataset_stats is not None else dataset_meta.stats)
        # Exponential moving average of the weights, used for inference (saved with the checkpoint).
        self.model_ema = copy.deepcopy(self.model).requires_grad_(False) if config.ema_decay > 0 else None
        self.register_buffer("ema_updates", torch.zeros((), dtype=torch.long), persistent=config.ema_decay > 0)
        # Prompts given with use_prompts (None: the library the pre-processor attaches) and the checkpoint the
        # policy was loaded from (its pre-processor normalises them). Neither is part of the state dict.
        self._prompt_library: PromptLibrary | None = None
        self._checkpoint: tuple[str, str | None] | None = None
        self.reset()

    @property
    def inference_model(self) -> ICRT:
        """The weights rollouts use: the moving average when ``ema_decay > 0``, else the trained ones."""
        return self.model_ema if self.model_ema is not None else self.model

    @torch.no_grad()
    def update(self) -> None:
        """After each optimizer step (lerobot-train calls it): move the EMA weights towards the new ones.

        The decay warms up as ``min(ema_decay, (1 + n) / (10 + n))`` so that early averages are not
        dominated by the random initialisation; buffers (codebook usage, fitted tokenizer state) are copied.
        """
        if self.model_ema is None:
            return
        n = int(self.ema_updates)
        decay = min(self.config.ema_decay, (1 + n) / (10 + n))
        for p_ema, p in zip(self.model_ema.parameters(), self.model.parameters(), strict=True):
            p_ema.lerp_(p.detach(), 1.0 - decay)
        for b_ema, b in zip(self.model_ema.buffers(), self.model.buffers(), strict=True):
            b_ema.copy_(b)
        self.ema_updates += 1

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config: ICRTHistatConfig | None = None, strict: bool = True,
                        **kwargs):
        """As LeRobot's, but strict by default (a missing weight is an error, not a random init), with a clear
        error for checkpoints of the earlier layout, and honouring the prompt options of ``config``.

        ``config`` is the checkpoint's config with overrides (``lerobot-eval --policy.path=CKPT --policy.*``).
        When it changes where prompts come from -- ``prompt_dataset_root`` / ``prompt_dataset_repo_id``, or
        how they are cut (``max_prompt_steps``, ``prompt_subsample``, ``prompt_library_episodes_per_task``) --
        the prompts are read from that dataset with :meth:`use_prompts` (an error if it cannot be read); a
        new ``prompt_episode`` is read from the prompt dataset when it is on disk (else it must be among the
        checkpoint's own prompt demonstrations). Prompt options on a checkpoint trained without prompts are
        an error.
        """
        path = os.path.join(str(pretrained_name_or_path), "model.safetensors")
        if os.path.isfile(path):
            from safetensors import safe_open

            with safe_open(path, "pt") as f:
                old = [k for k in f.keys() if k.startswith("stats_")]
            if old:
                raise ValueError(
                    f"{pretrained_name_or_path} is an icrt_histat checkpoint of lerobot-histat 0.1 (the policy kept "
                    "its own normalisation statistics and read prompts from disk; weights are not under 'model.'). "
                    "This version keeps statistics and prompts in the pre-processor: retrain it with lerobot-train "
                    "(same options), or evaluate it with lerobot-histat 0.1."
                )
        policy = super().from_pretrained(pretrained_name_or_path, config=config, strict=strict, **kwargs)
        policy._checkpoint = (str(pretrained_name_or_path), kwargs.get("revision"))
        if config is not None:
            from lerobot.configs.policies import PreTrainedConfig

            hub = {k: kwargs[k] for k in ("revision", "cache_dir", "token", "local_files_only") if k in kwargs}
            policy._honour_prompt_options(PreTrainedConfig.from_pretrained(pretrained_name_or_path, **hub))
        return policy

    # Options that decide which demonstrations the prompts are and how they are cut; the checkpoint's own
    # library was made with the saved values, so changing one means reading the prompts from their dataset.
    PROMPT_SOURCE_OPTIONS = ("prompt_dataset_root", "prompt_dataset_repo_id", "max_prompt_steps", "prompt_subsample",
                             "prompt_library_episodes_per_task")
    PROMPT_CHOICE_OPTIONS = ("prompt_task", "prompt_episode", "prompt_sampling")

    def _honour_prompt_options(self, saved: ICRTHistatConfig) -> None:
        """Compare the (overridden) config with the checkpoint's saved one; act on or refuse what changed."""
        cfg = self.config

        def value(c, name):
            v = getattr(c, name, None)
            return os.path.normpath(os.path.expanduser(str(v))) if name == "prompt_dataset_root" and v else v

        changed = [n for n in self.PROMPT_SOURCE_OPTIONS if value(cfg, n) != value(saved, n)]
        flags = lambda names: ", ".join(f"--policy.{n}={getattr(cfg, n)}" for n in names)  # noqa: E731
        if not cfg.use_prompt:
            asked = changed + [n for n in self.PROMPT_CHOICE_OPTIONS if value(cfg, n) != value(saved, n)]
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
            # holds only the first few episodes per task); otherwise choose_prompts looks for it in the library.
            on_disk = root is not None and os.path.isfile(os.path.join(os.path.expanduser(root), "meta", "info.json"))
            if cfg.prompt_episode is None or cfg.prompt_episode == saved.prompt_episode or not on_disk:
                return
            changed = ["prompt_episode"]
        try:
            self.use_prompts(root, repo_id=repo_id)
        except PromptBankError as e:
            raise PromptBankError(f"{flags(changed)}: cannot take the prompts from that dataset: {e}") from e

    # -- prompts -------------------------------------------------------------------------------------
    def use_prompts(self, dataset_or_root, *, repo_id: str | None = None, episodes: list[int] | None = None,
                    preprocessor=None) -> PromptLibrary:
        """Take the rollout prompts from a local LeRobotDataset of demonstrations (any, e.g. of a task the
        checkpoint never saw) instead of the ones the checkpoint carries.

        Args:
            dataset_or_root: an opened ``LeRobotDataset`` or the folder of one (``repo_id`` is then only its
                name; None with ``repo_id``: LeRobot's local copy of that repo). Nothing is downloaded.
            episodes: which demonstrations; default ``[config.prompt_episode]`` if that is set, else the first
                ``config.prompt_library_episodes_per_task`` episodes of every task.
            preprocessor: the policy's pre-processor; default: the one saved with the checkpoint this policy was
                loaded from. Its prompt normaliser (the training statistics) normalises the prompts.

        The dataset's features must have the checkpoint's shapes. At every ``reset()`` the policy picks one
        demonstration per environment by the task text of the observation, as before (``prompt_task``,
        ``prompt_episode``, ``prompt_sampling`` apply). Returns the :class:`PromptLibrary` now in use.
        Raises :class:`PromptBankError` (with the fix) for a use_prompt=false policy, a missing dataset, a
        feature of the wrong shape or an unknown episode. ``lerobot-eval --policy.path=CKPT
        --policy.prompt_dataset_root=DIR`` calls this.
        """
        path, revision = self._checkpoint or (None, None)
        if self.config.pretrained_path is not None:
            path = str(self.config.pretrained_path)
        self._prompt_library = PromptLibrary.from_dataset(
            self.config, dataset_or_root, repo_id=repo_id, episodes=episodes, preprocessor=preprocessor,
            pretrained_path=path, revision=revision)
        self.reset()
        return self._prompt_library

    @property
    def prompt_library(self) -> PromptLibrary | None:
        """The prompts given with :meth:`use_prompts` (None: the library the pre-processor attaches is used)."""
        return self._prompt_library

    # -- setup helpers -------------------------------------------------------------------------------
    def _fit_tokenizer(self, meta, stats) -> None:
        """Fit FAST/binning on the training actions, normalised as the pre-processor will normalise them."""
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
        from lerobot.processor import NormalizerProcessorStep, create_transition
        from lerobot.processor import TransitionKey

        ds = LeRobotDataset(meta.repo_id, root=meta.root)
        cols = ds.hf_dataset.select_columns(["action", "episode_index"]).with_format("numpy")[:]
        actions = torch.from_numpy(np.asarray(cols["action"], dtype=np.float32))
        norm = NormalizerProcessorStep(features=self.config.output_features,
                                       norm_map=self.config.normalization_mapping, stats=stats)
        actions = norm(create_transition(action=actions))[TransitionKey.ACTION]
        logger.info("fitting tokenizer %s on %d normalised training actions", self.config.tokenizer.type,
                    len(actions))
        self.model.tokenizer.fit(actions, torch.from_numpy(np.asarray(cols["episode_index"], dtype=np.int64)))

    def get_optim_params(self) -> list[dict]:
        """Three AdamW groups: weight matrices (weight decay), norms/biases/embedding tables (no decay), and
        the tokenizer (its own lr and weight decay)."""
        tok = {id(p) for p in self.model.tokenizer.parameters()}
        decay, no_decay = [], []
        for name, p in self.named_parameters():
            if not p.requires_grad or id(p) in tok:
                continue
            (decay if p.ndim >= 2 and "norm" not in name else no_decay).append(p)
        groups = [{"params": decay}, {"params": no_decay, "weight_decay": 0.0}]
        tok_params = [p for p in self.model.tokenizer.parameters() if p.requires_grad]
        if tok_params:
            groups.append({"params": tok_params, "lr": self.config.tokenizer_lr,
                           "weight_decay": self.config.tokenizer_weight_decay})
        return groups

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

        # Query: o_1, a_1, ..., o_N (the last action token would be seen by no prediction).
        q_obs = m.observation_tokens(batch)
        q_act, q_out = m.action_tokens(actions[:, : L - 1 + N], N, None if ts is None else ts[:, : L - 1 + N],
                                       act_pad[:, : L - 1 + N])
        query = interleave(q_obs, q_act)[:, :-1]
        query_valid = q_valid.repeat_interleave(2, dim=1)[:, :-1]
        tok_outs = [(q_out, float(q_valid.sum()))]

        if cfg.use_prompt:
            if PROMPT_INDEX not in batch:
                raise ValueError(
                    "training with prompts needs the prompt demonstrations the icrt_histat pre-processor adds "
                    "(prompt.* keys and prompt_index): pass the batch through make_icrt_histat_pre_post_processors' "
                    "pre-processor (lerobot-train does), or set --policy.use_prompt=false"
                )
            prompt = split_prompt(batch)
            p_x, p_valid, p_out = m.prompt_tokens(prompt)
            tok_outs.append((p_out, float((~prompt["is_pad"]).sum())))
            h = m(query, query_valid, p_x, p_valid, batch[PROMPT_INDEX])
        else:
            h = m(query, query_valid)
        pred = m.chunks(h[:, ::2])  # (B, N, C, A) at the observation tokens

        # Targets: query step i -> actions i .. i+C-1 (after the L-1 history actions).
        tgt = actions[:, L - 1 :].unfold(1, C, 1).transpose(-1, -2)  # (B, N, C, A)
        keep = (~act_pad[:, L - 1 :].unfold(1, C, 1)) & q_valid[:, :, None]  # (B, N, C)
        err = (pred - tgt).abs().mean(-1) * keep
        per_sample = err.sum((1, 2)) / keep.sum((1, 2)).clamp(min=1)
        l1 = err.sum() / keep.sum().clamp(min=1)

        # Tokenizer losses, averaged over its calls weighted by real steps.
        wsum = sum(w for _, w in tok_outs) or 1.0
        tok_loss = sum(o.loss * (w / wsum) for o, w in tok_outs)
        info: dict[str, float] = {"l1_loss": float(l1.detach()), "tokenizer_loss": float(tok_loss.detach())}
        for o, w in tok_outs:
            for name, v in o.losses.items():
                info[f"tok_{name}"] = info.get(f"tok_{name}", 0.0) + float(v.detach()) * w / wsum
            for name, v in o.metrics.items():
                info[f"tok_{name}"] = info.get(f"tok_{name}", 0.0) + float(v) * w / wsum
        info["prompt_steps"] = tok_outs[1][1] / len(prompt["is_pad"]) if cfg.use_prompt else 0.0
        if reduction == "none":
            return per_sample + tok_loss, info
        loss = l1 + tok_loss
        info["loss"] = float(loss.detach())
        return loss, info

    # -- inference -----------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the rollout: the next ``select_action`` picks and encodes the prompt(s) again."""
        self._context: RolloutContext | None = None
        # Steps not yet in the context: observations since the last decoder call and the actions executed
        # between them (a chunk queue runs the decoder once per n_action_steps, on all of them at once).
        self._pending_obs: list[dict[str, Tensor]] = []
        self._pending_actions: list[Tensor] = []
        self._action_history: Tensor | None = None  # last L-1 executed actions (chunk tokenizers)
        self._queue: deque = deque(maxlen=self.config.n_action_steps)
        self._ensembler = (ChunkEnsembler(self.config.temporal_ensemble_coeff, self.config.chunk_size)
                           if self.config.temporal_ensemble_coeff is not None else None)
        self._steps = 0
        self._prompt_draws = np.random.default_rng(self.config.seed)

    @property
    def context(self) -> RolloutContext | None:
        """The rollout's decoder context (prompt + the query steps it holds), or None before the first step."""
        return self._context

    def _prompts(self, batch: dict[str, Any], device=None) -> tuple[dict[str, Any], str]:
        """The prompt library to choose from (``prompt.*`` entries) and a description of it: the policy's own
        (:meth:`use_prompts`) or the one the pre-processor attached to ``batch``."""
        if self._prompt_library is not None:
            return self._prompt_library.batch(device), self._prompt_library.source
        if f"{PROMPT}task" not in batch:
            raise PromptBankError(
                "the observation carries no prompt library and the policy holds none: pass the observation through "
                "the icrt_histat pre-processor saved with the checkpoint (lerobot-eval does), or give the policy "
                "prompt demonstrations with policy.use_prompts(<dataset root>) (lerobot-eval: "
                "--policy.prompt_dataset_root=<dataset root>)"
            )
        return batch, "checkpoint's prompt library"

    def choose_prompts(self, batch: dict[str, Any], n: int) -> Tensor:
        """Library rows ``(n,)`` of the prompt each environment reads, by the task text of the observation
        (``batch["task"]``) or ``--policy.prompt_task``; ``prompt_episode`` / ``prompt_sampling`` choose among
        a task's demonstrations. The library is the policy's own if :meth:`use_prompts` gave it one, else the
        one the pre-processor attached."""
        cfg = self.config
        lib, source = self._prompts(batch)
        texts = [t.strip() for t in lib[f"{PROMPT}task"]]
        episodes = lib[f"{PROMPT}episode_index"].tolist()
        fix = ("lerobot-eval --policy.prompt_dataset_root=<folder of a LeRobotDataset with demonstrations of it> "
               "(Python: policy.use_prompts(<folder>))")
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
                    f"policy demonstrations of this task: {fix}; or pass --policy.prompt_task=<one of them>"
                )
            if cfg.prompt_episode is not None:
                pick = [i for i in cands if episodes[i] == cfg.prompt_episode]
                if not pick:
                    raise PromptBankError(
                        f"--policy.prompt_episode={cfg.prompt_episode} is not among the prompt demonstrations of "
                        f"task {text!r} in the {source} (episodes {[episodes[i] for i in cands]}); pick one of "
                        f"those, or take the prompts from the dataset that holds it: {fix}"
                    )
                rows.append(pick[0])
            elif cfg.prompt_sampling == "random":
                rows.append(cands[int(self._prompt_draws.integers(len(cands)))])
            else:
                rows.append(cands[0])
        return torch.tensor(rows, dtype=torch.long)

    def _encode_prompts(self, batch: dict[str, Any], B: int, device) -> tuple[Tensor, Tensor]:
        if not self.config.use_prompt:
            return (torch.zeros(B, 0, self.config.d_model, device=device),
                    torch.zeros(B, 0, dtype=torch.bool, device=device))
        rows = self.choose_prompts(batch, B).to(device)
        lib, _ = self._prompts(batch, device)
        prompt = {k: v.index_select(0, rows) for k, v in split_prompt(lib).items() if isinstance(v, Tensor)}
        p_x, p_valid, _ = self.inference_model.prompt_tokens(prompt, with_losses=False)
        return p_x, p_valid

    def _observation(self, batch: dict[str, Any], lead: int) -> dict[str, Tensor]:
        keys = self.inference_model.obs_encoder.keys
        missing = [k for k in keys if k not in batch]
        if missing:
            raise ObservationShapeError(f"observation is missing {missing}; the policy needs {keys}")
        obs = {k: batch[k] for k in keys}
        self.inference_model.obs_encoder.check(obs, lead=lead)
        return obs

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Any], **kwargs) -> Tensor:
        """Stateless: the normalised chunk ``(B, chunk_size, A)`` for the LAST observation in ``batch``.

        ``batch`` holds the prompt library (added by the pre-processor) and either one observation per env
        ``(B, ...)``, or a window ``(B, T, ...)`` with the actions executed between its steps in
        ``batch["action"] (B, T-1, A)``; at most the last ``n_query_steps`` steps are used, as in training.
        ``select_action``'s rollout state is neither read nor changed.
        """
        m = self.inference_model
        key = m.obs_encoder.keys[0]
        windowed = batch[key].ndim == len(self.config.input_features[key].shape) + 2
        obs = self._observation(batch, lead=2 if windowed else 1)
        if not windowed:
            obs = {k: v[:, None] for k, v in obs.items()}
        T = obs[key].shape[1]
        keep = min(T, self.config.n_query_steps)
        o_tok = m.observation_tokens({k: v[:, T - keep:] for k, v in obs.items()})
        if keep > 1:
            acts = batch[ACTION][:, -(keep - 1):]
            a_tok, _ = m.action_tokens(m.with_history(acts), keep - 1, with_losses=False)
            query = torch.cat([interleave(o_tok[:, :-1], a_tok), o_tok[:, -1:]], dim=1)
        else:
            query = o_tok
        B, device = query.shape[0], query.device
        p_x, p_valid = self._encode_prompts(batch, B, device)
        valid = torch.ones(query.shape[:2], dtype=torch.bool, device=device)
        return m.chunks(m(query, valid, p_x, p_valid)[:, -1])

    @torch.no_grad()
    def select_action(self, batch: dict[str, Any], **kwargs) -> Tensor:
        """One normalised action ``(B, A)`` per call.

        A new chunk is predicted every ``n_action_steps`` steps; the action is the temporal ensemble of the
        chunks covering this step, or (``temporal_ensemble_coeff=None``) the next action of the newest chunk.
        Every observation and executed action enters the context, as in training; the decoder runs only when
        a chunk is needed, on all the steps since the last one at once.
        """
        if self.training:  # walking every module per step costs time; lerobot-eval is in eval mode already
            self.eval()
        obs = self._observation(batch, lead=1)
        B = next(iter(obs.values())).shape[0]
        if self._context is None:
            self._context = RolloutContext(self.inference_model.decoder, self.config.n_query_steps)
            self._context.start(*self._encode_prompts(batch, B, next(iter(obs.values())).device))
        elif self._context.batch_size != B:
            raise ValueError(f"batch size changed from {self._context.batch_size} to {B} mid-rollout; call reset()")
        self._pending_obs.append(obs)
        if self._steps % self.config.n_action_steps == 0:  # a new chunk every n_action_steps steps
            chunk = self.inference_model.chunks(self._flush()[:, -1])
            if self._ensembler is not None:
                self._ensembler.add(chunk)
            else:
                self._queue.clear()
                self._queue.extend(chunk[:, : self.config.n_action_steps].transpose(0, 1))
        action = self._ensembler.next_action() if self._ensembler is not None else self._queue.popleft()
        self._steps += 1
        self._pending_actions.append(action)
        return action

    def _flush(self) -> Tensor:
        """Append the pending ``[a_s, o_s+1, ..., a_t-1, o_t]`` to the context; their decoder outputs."""
        m = self.inference_model
        obs = {k: torch.stack([o[k] for o in self._pending_obs], dim=1) for k in self._pending_obs[0]}
        tokens = m.observation_tokens(obs)
        if self._pending_actions:
            acts = torch.stack(self._pending_actions, dim=1)
            L = m.chunk_len
            hist = self._action_history if self._action_history is not None else acts[:, :1].expand(-1, L - 1, -1)
            seq = torch.cat([hist, acts], dim=1)
            a_tok, _ = m.action_tokens(seq, acts.shape[1], with_losses=False)
            tokens = interleave(a_tok, tokens)
            self._action_history = seq[:, seq.shape[1] - (L - 1):]
        self._pending_obs, self._pending_actions = [], []
        return self._context.append(tokens)
