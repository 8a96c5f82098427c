"""ICRT in-context policy (Fu et al. 2024) with a pluggable action tokenizer (HiST-AT by default).

Sequence: ``[o_p1, a_p1, ..., o_pM, a_pM, o_q1, a_q1, ..., o_qN, a_qN]`` -- a prompt demonstration of the
task, then the query -- through a causal LLaMA-style decoder. The output at each query observation token
predicts the next ``chunk_size`` actions (MLP head, L1 loss). Prompt tokens and action tokens get no loss.

Action tokens. The tokenizer gives one embedding per action. Tokenizers that need whole chunks
(``min_seq_len = L > 1``, e.g. FAST) embed the chunk STARTING at a position; to keep the query causal
(an action token must not reveal future actions) the token of step t is the chunk of the L actions
ENDING at t: the policy prepends the previous L-1 actions (training: extra past action frames via
``action_delta_indices``; LeRobot repeats the first action before an episode start, and the policy
does the same at inference and for prompts).

Training prompts come from :class:`~lerobot_histat.datasets.prompt_bank.PromptBank` (another episode of
the same task). Inference: ``reset()`` clears the context; the first ``select_action`` after it picks a
prompt per environment (by the task text in ``batch["task"]``, or ``set_prompt``), encodes it ONCE into
the KV cache, and every later call appends only the previous executed action token and the new
observation token.

Long rollouts: when the next step would not fit ``max_seq_len``, the oldest half of the query steps is
dropped (the prompt is kept) and the cache is rebuilt once from the kept token embeddings, with positions
renumbered contiguously (rotary embeddings are relative, so this equals running the shortened sequence).
"""

from __future__ import annotations

import logging
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from lerobot.configs.types import FeatureType
from lerobot.policies.act.modeling_act import ACTTemporalEnsembler
from lerobot.policies.pretrained import PreTrainedPolicy

from lerobot_histat.datasets.prompt_bank import PromptBank, PromptBankError, PromptEpisode
from lerobot_histat.policies.icrt_histat.configuration_icrt_histat import (
    ACTION,
    OBS_ENV_STATE,
    OBS_STATE,
    ICRTHistatConfig,
)
from lerobot_histat.policies.observation_encoder import ObservationEncoder, ObservationShapeError, mlp
from lerobot_histat.policies.transformer import CausalDecoder, DecoderConfig, KVCache
from lerobot_histat.tokenizers.base import make_tokenizer

logger = logging.getLogger(__name__)

_STATS = ("mean", "std", "min", "max")


class ICRTHistatPolicy(PreTrainedPolicy):
    config_class = ICRTHistatConfig
    name = "icrt_histat"

    def __init__(self, config: ICRTHistatConfig, dataset_stats: dict[str, dict[str, Any]] | None = None,
                 dataset_meta=None, **kwargs):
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
            self._check_dataset_features(dataset_meta)
        self.state_keys = [k for k in (OBS_STATE, OBS_ENV_STATE) if k in config.input_features]
        self.image_keys = sorted(config.image_features)
        self.action_dim = config.action_feature.shape[0]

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

        # Normalisation statistics live in the policy (saved with it) so that prompts -- which bypass the
        # pre-processor -- are normalised exactly like the query (same LeRobot code, same numbers).
        self._stat_names: dict[str, dict[str, str]] = {}
        for key in [*self.state_keys, *self.image_keys, ACTION]:
            ft = config.input_features.get(key) or config.output_features[key]
            shape = (ft.shape[0], 1, 1) if ft.type is FeatureType.VISUAL else tuple(ft.shape)
            self._stat_names[key] = {}
            for s in _STATS:
                name = f"stats_{key.replace('.', '_')}_{s}"
                self.register_buffer(name, torch.full(shape, float("inf")))
                self._stat_names[key][s] = name
        if dataset_stats is not None:
            self.load_stats(dataset_stats)

        # Episode lengths (for tokenizer timestamps) from the training dataset's metadata.
        self.register_buffer("episode_lengths", torch.zeros(0, dtype=torch.long), persistent=False)
        self.register_buffer("episode_starts", torch.zeros(0, dtype=torch.long), persistent=False)
        self._bank: PromptBank | None = None
        if dataset_meta is not None:
            eps = dataset_meta.episodes.with_format("numpy")
            lengths = np.zeros(int(np.max(eps["episode_index"])) + 1, dtype=np.int64)
            lengths[eps["episode_index"]] = eps["length"]
            starts = np.zeros_like(lengths)
            starts[eps["episode_index"]] = eps["dataset_from_index"]
            self.episode_lengths, self.episode_starts = torch.from_numpy(lengths), torch.from_numpy(starts)
            if config.prompt_dataset_repo_id is None:
                # Remembered in the saved config: lerobot-eval finds its prompts with no extra flags.
                config.prompt_dataset_repo_id = dataset_meta.repo_id
                config.prompt_dataset_root = str(Path(dataset_meta.root).resolve())
            self._train_meta = dataset_meta
            if self.tokenizer.requires_fit and not self.tokenizer.is_fitted:
                self._fit_tokenizer()
        self._user_prompts: list[PromptEpisode] | None = None
        self._infer_bank: PromptBank | None = None
        self.reset()

    # -- setup helpers -------------------------------------------------------------------------------
    def _check_dataset_features(self, meta) -> None:
        from lerobot.utils.feature_utils import dataset_to_policy_features

        feats = dataset_to_policy_features(meta.features)
        for key, ft in {**self.config.input_features, **self.config.output_features}.items():
            if key not in feats:
                raise ValueError(
                    f"the policy config has feature {key!r} but the dataset {meta.repo_id!r} does not (it has "
                    f"{sorted(feats)}); train with a matching dataset or clear --policy.input_features"
                )
            if tuple(feats[key].shape) != tuple(ft.shape):
                raise ValueError(
                    f"feature {key!r} has shape {tuple(feats[key].shape)} in dataset {meta.repo_id!r} but "
                    f"{tuple(ft.shape)} in the policy config; they must match (resize or retrain)"
                )

    def load_stats(self, dataset_stats: dict[str, dict[str, Any]]) -> None:
        """Copy dataset statistics (as LeRobot's ``meta.stats``) into the policy's buffers."""
        for key, names in self._stat_names.items():
            for s, name in names.items():
                if key in dataset_stats and s in dataset_stats[key]:
                    buf = getattr(self, name)
                    val = torch.as_tensor(np.asarray(dataset_stats[key][s]), dtype=torch.float32)
                    buf.copy_(val.reshape(buf.shape))

    def _stats_dict(self) -> dict[str, dict[str, Tensor]]:
        out = {}
        for key, names in self._stat_names.items():
            vals = {s: getattr(self, n) for s, n in names.items() if torch.isfinite(getattr(self, n)).all()}
            if vals:
                out[key] = vals
        return out

    def normalize(self, data: dict[str, Tensor]) -> dict[str, Tensor]:
        """Normalise state/env/camera/action tensors of ``data`` with LeRobot's own normaliser and the
        policy's statistics: the same result as the pre-processor gives for the query."""
        from lerobot.processor.normalize_processor import NormalizerProcessorStep

        stats = self._stats_dict()
        needed = [k for k in data if k in self._stat_names and self._feature_type(k).value in
                  {str(getattr(m, "value", m)) for m in self.config.normalization_mapping}]
        missing = [k for k in needed if k not in stats]
        if missing:
            raise ValueError(
                f"the policy has no dataset statistics for {missing}, so prompts cannot be normalised; create it "
                "from a dataset (make_policy(cfg, ds_meta=...)) or call policy.load_stats(dataset.meta.stats)"
            )
        features = {**self.config.input_features, **self.config.output_features}
        norm = NormalizerProcessorStep(features=features, norm_map=self.config.normalization_mapping,
                                       stats={k: {s: v.cpu() for s, v in d.items()} for k, d in stats.items()})
        out = dict(data)
        for k, v in data.items():
            if k in self._stat_names:
                out[k] = norm._apply_transform(v.float(), k, self._feature_type(k))
        return out

    def _feature_type(self, key: str) -> FeatureType:
        ft = self.config.input_features.get(key) or self.config.output_features[key]
        return ft.type

    def _get_train_bank(self) -> PromptBank:
        if self._bank is None:
            meta = getattr(self, "_train_meta", None)
            if meta is None:
                raise PromptBankError(
                    "training with prompts needs the training dataset: create the policy with "
                    "make_policy(cfg, ds_meta=dataset.meta) (lerobot-train does), or set --policy.use_prompt=false"
                )
            self._bank = PromptBank.from_repo(
                meta.repo_id, meta.root, state_keys=self.state_keys, image_keys=self.image_keys,
                max_prompt_steps=self.config.max_prompt_steps, subsample=self.config.prompt_subsample,
                allow_same_episode=self.config.allow_same_episode_prompt, seed=self.config.seed,
                cache_images=self.config.prompt_cache_images,
            )
        return self._bank

    def _fit_tokenizer(self) -> None:
        actions, episodes = self._get_train_bank().all_actions()
        actions = self.normalize({ACTION: actions})[ACTION]
        logger.info("fitting tokenizer %s on %d normalised training actions", self.config.tokenizer.type,
                    len(actions))
        self.tokenizer.fit(actions, episodes)

    def get_optim_params(self) -> list[dict]:
        tok = [p for p in self.tokenizer.parameters() if p.requires_grad]
        tok_ids = {id(p) for p in tok}
        rest = [p for p in self.parameters() if p.requires_grad and id(p) not in tok_ids]
        groups = [{"params": rest}]
        if tok:
            groups.append({"params": tok, "lr": self.config.tokenizer_lr,
                           "weight_decay": self.config.tokenizer_weight_decay})
        return groups

    def generate_model_card(self, dataset_repo_id, model_type, license, tags, cfg=None, dataset_meta=None):
        """Hub README: what the policy is, which tokenizer, which dataset (rendered offline; LeRobot's
        default card validates over HTTP and does not mention the tokenizer)."""
        from lerobot_histat.policies.icrt_histat.model_card import build_model_card

        return build_model_card(self.config, dataset_repo_id, cfg=cfg, dataset_meta=dataset_meta,
                                license=license, tags=tags)

    # -- tokens --------------------------------------------------------------------------------------
    @property
    def _chunk_len(self) -> int:
        """L: how many actions one action token covers (1 for per-action tokenizers)."""
        return int(getattr(self.tokenizer, "min_seq_len", 1))

    def _tokenize(self, actions: Tensor, timestamps: Tensor, is_pad: Tensor, n_out: int):
        """Action tokens for sequences whose first L-1 entries are history (see module docstring).

        ``actions (B, L-1+S, A)`` -> tokens ``(B, n_out, d_model)`` (positions 0..n_out-1) and the
        tokenizer output. Per-action tokenizers (L = 1) see the sequence as is.
        """
        out = self.tokenizer(actions, timestamps, is_pad)
        emb = out.embeddings[:, :n_out]
        if self.config.detach_action_tokens:
            emb = emb.detach()
        return self.action_proj(emb), out

    def _with_history(self, x: Tensor) -> Tensor:
        """Prepend L-1 copies of the first step (LeRobot's padding before an episode start)."""
        L = self._chunk_len
        return torch.cat([x[:, :1].expand(-1, L - 1, *x.shape[2:]), x], dim=1) if L > 1 else x

    def _prompt_tokens(self, prompt: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor, Any]:
        """Normalised prompt batch -> (obs tokens, action tokens, valid (B, M), tokenizer output)."""
        pad = prompt["prompt_is_pad"]
        M = pad.shape[1]
        obs_tok = self.obs_encoder({k: prompt[k] for k in self.obs_encoder.keys}, lead=2)
        act_tok, out = self._tokenize(self._with_history(prompt[ACTION]), self._with_history(prompt["timestamps"]),
                                      self._with_history(pad), M)
        return obs_tok, act_tok, ~pad, out

    @staticmethod
    def _interleave(obs: Tensor, act: Tensor) -> Tensor:
        B, T, D = obs.shape
        return torch.stack([obs, act], dim=2).reshape(B, 2 * T, D)

    @staticmethod
    def _positions(valid: Tensor, start: Tensor | None = None) -> Tensor:
        """Position ids counting only valid tokens (pads get the id of the previous token)."""
        pos = valid.long().cumsum(1) - 1
        if start is not None:
            pos = pos + start[:, None]
        return pos.clamp(min=0)

    # -- training ------------------------------------------------------------------------------------
    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        cfg = self.config
        L, N, C, A = self._chunk_len, cfg.n_query_steps, cfg.chunk_size, self.action_dim
        device = batch[ACTION].device
        actions, act_pad = batch[ACTION], batch.get("action_is_pad")
        if actions.ndim != 3 or actions.shape[1] != L - 1 + N + C - 1:
            raise ValueError(
                f"batch['action'] must have shape (B, {L - 1 + N + C - 1}, {A}) (action_delta_indices), got "
                f"{tuple(actions.shape)}; train through lerobot-train or build the batch with "
                "delta_timestamps from config.observation_delta_indices/action_delta_indices"
            )
        B = actions.shape[0]
        if act_pad is None:
            act_pad = torch.zeros(actions.shape[:2], dtype=torch.bool, device=device)
        obs = {k: batch[k] for k in self.obs_encoder.keys}
        obs_pad = next((batch[f"{k}_is_pad"] for k in self.obs_encoder.keys if f"{k}_is_pad" in batch), None)
        q_valid = ~obs_pad if obs_pad is not None else torch.ones(B, N, dtype=torch.bool, device=device)

        # Query tokens.
        q_obs = self.obs_encoder(obs, lead=2)  # (B, N, D)
        ts = self._query_timestamps(batch, L + N - 1)
        q_act, q_out = self._tokenize(actions[:, : L - 1 + N], ts, act_pad[:, : L - 1 + N], N)
        tok_outs = [(q_out, float(q_valid.sum()))]
        q_x = self._interleave(q_obs, q_act)
        q_v = q_valid.repeat_interleave(2, dim=1)

        # Prompt tokens.
        if cfg.use_prompt:
            if "episode_index" not in batch or "task_index" not in batch:
                raise ValueError(
                    "training with prompts needs batch['episode_index'] and batch['task_index'] (LeRobotDataset "
                    "provides them) to draw another episode of the same task; or set --policy.use_prompt=false"
                )
            prompt, _ = self._get_train_bank().sample(batch["episode_index"].cpu(), batch["task_index"].cpu())
            prompt = {k: v.to(device) for k, v in self.normalize(prompt).items()}
            p_obs, p_act, p_valid, p_out = self._prompt_tokens(prompt)
            tok_outs.append((p_out, float(p_valid.sum())))
            x = torch.cat([self._interleave(p_obs, p_act), q_x], dim=1)
            valid = torch.cat([p_valid.repeat_interleave(2, dim=1), q_v], dim=1)
            prompt_len = 2 * p_obs.shape[1]
        else:
            x, valid, prompt_len = q_x, q_v, 0
        h = self.decoder(x, self._positions(valid), valid)
        self._last_layout = {"prompt_len": prompt_len, "query_obs": torch.arange(prompt_len, x.shape[1], 2)}
        pred = self.head(h[:, prompt_len::2]).view(B, N, C, A)

        # Targets: query step i -> actions i .. i+C-1 (after the L-1 history actions).
        tgt = actions[:, L - 1 :].unfold(1, C, 1).permute(0, 1, 3, 2)  # (B, N, C, A)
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
        info["prompt_steps"] = float(prompt_len // 2)
        if reduction == "none":
            return per_sample + tok_loss, info
        loss = l1 + tok_loss
        info["loss"] = float(loss.detach())
        return loss, info

    def _query_timestamps(self, batch: dict[str, Tensor], n: int) -> Tensor | None:
        """frame_index / (episode_length - 1) for the n actions of the query (incl. L-1 history).

        LeRobot's pre-processor keeps ``index`` and ``episode_index`` (not ``frame_index``), so the frame
        index is ``index - episode start`` from the training dataset's metadata."""
        if "episode_index" not in batch or self.episode_lengths.numel() == 0:
            return None
        ep = batch["episode_index"].long().to(self.episode_lengths.device)
        if int(ep.max()) >= self.episode_lengths.numel():
            return None
        if "frame_index" in batch:
            frame = batch["frame_index"].long()
        elif "index" in batch:
            frame = batch["index"].long() - self.episode_starts[ep].to(batch["index"].device)
        else:
            return None
        L, device = self._chunk_len, batch[ACTION].device
        length = self.episode_lengths[ep].to(device).float()
        f = frame.to(device)[:, None] + torch.arange(-(L - 1), n - (L - 1), device=device)
        f = torch.minimum(f.clamp(min=0).float(), (length - 1)[:, None])
        return f / (length - 1).clamp(min=1)[:, None]

    # -- inference -----------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the rollout context; the next ``select_action`` chooses and encodes the prompt(s)."""
        self._cache: KVCache | None = None
        self._hist: dict[str, Tensor] | None = None  # token embeddings/valid/positions kept for rebuilds
        self._last_action: Tensor | None = None
        self._act_window: deque | None = None
        self._step = 0
        self._action_queue: deque = deque(maxlen=self.config.n_action_steps)
        self._ensembler = (ACTTemporalEnsembler(self.config.temporal_ensemble_coeff, self.config.chunk_size)
                           if self.config.temporal_ensemble_coeff is not None else None)

    def set_prompt(self, prompt: PromptEpisode | list[PromptEpisode] | None = None, *, dataset=None,
                   episode_index: int | None = None, states: Tensor | np.ndarray | None = None,
                   env_states: Tensor | np.ndarray | None = None, images: dict[str, Tensor] | None = None,
                   actions: Tensor | np.ndarray | None = None, timestamps: Tensor | np.ndarray | None = None,
                   episode_length: int | None = None) -> None:
        """Hand in the prompt demonstration (unnormalised, as the dataset stores it) for the next rollout(s).

        One of: ``prompt`` (a :class:`PromptEpisode`, or a list, one per environment); ``dataset`` (a local
        ``LeRobotDataset``) + ``episode_index``; or raw ``states (M, S)``, ``env_states (M, E)``,
        ``images {camera: (M, C, H, W)}`` floats as the dataset gives them, ``actions (M, A)`` and optional
        ``timestamps (M,)`` (default ``linspace(0, 1, M)``) and ``episode_length`` (frames of the original
        episode, default M; it scales the query's action timestamps). ``set_prompt(None)`` returns to automatic
        prompts. Takes effect now (the context is reset).
        """
        if dataset is not None:
            if episode_index is None:
                raise ValueError("set_prompt(dataset=...) needs episode_index=<an episode of that dataset>")
            bank = PromptBank(dataset, self.state_keys, self.image_keys, self.config.max_prompt_steps,
                              self.config.prompt_subsample, seed=self.config.seed, rank=0)
            prompt = bank.get_episode(episode_index)
        elif actions is not None:
            actions = torch.as_tensor(np.asarray(actions), dtype=torch.float32)
            m = actions.shape[0]
            data = {ACTION: actions}
            for key, val in ((OBS_STATE, states), (OBS_ENV_STATE, env_states)):
                if key in self.state_keys:
                    if val is None:
                        raise ValueError(f"set_prompt: the policy uses {key!r}; pass it "
                                         f"({'states' if key == OBS_STATE else 'env_states'}=...)")
                    data[key] = torch.as_tensor(np.asarray(val), dtype=torch.float32)
            for key in self.image_keys:
                if images is None or key not in images:
                    raise ValueError(f"set_prompt: the policy uses camera {key!r}; pass images={{{key!r}: (M, C, H, W)}}")
                data[key] = torch.as_tensor(images[key]).float()
            for k, v in data.items():
                if v.shape[0] != m:
                    raise ValueError(f"set_prompt: {k!r} has {v.shape[0]} steps but actions has {m}")
            ts = torch.linspace(0, 1, m) if timestamps is None else torch.as_tensor(np.asarray(timestamps)).float()
            prompt = PromptEpisode(-1, -1, data, ts, int(episode_length or m))
        if prompt is None:
            self._user_prompts = None
        else:
            prompts = prompt if isinstance(prompt, list) else [prompt]
            for p in prompts:
                missing = [k for k in self.obs_encoder.keys if k not in p.data]
                if missing:
                    raise ValueError(f"set_prompt: the prompt has no {missing}; the policy needs {self.obs_encoder.keys}")
                self.obs_encoder.check({k: p.data[k] for k in self.obs_encoder.keys}, lead=1)
                if p.data[ACTION].shape[-1] != self.action_dim:
                    raise ValueError(f"prompt actions have dimension {p.data[ACTION].shape[-1]}, the policy "
                                     f"{self.action_dim}")
            self._user_prompts = prompts
        self.reset()

    def _inference_bank(self) -> PromptBank:
        if self._infer_bank is None:
            cfg = self.config
            if cfg.prompt_dataset_repo_id is None:
                raise PromptBankError(
                    "no prompt dataset: set --policy.prompt_dataset_repo_id/--policy.prompt_dataset_root (the "
                    "training dataset is remembered automatically), or call policy.set_prompt(...)"
                )
            self._infer_bank = PromptBank.from_repo(
                cfg.prompt_dataset_repo_id, cfg.prompt_dataset_root, state_keys=self.state_keys,
                image_keys=self.image_keys, max_prompt_steps=cfg.max_prompt_steps, subsample=cfg.prompt_subsample,
                allow_same_episode=True, seed=cfg.seed, rank=0, cache_images=cfg.prompt_cache_images,
            )
        return self._infer_bank

    def _choose_prompts(self, batch: dict[str, Any], B: int) -> list[PromptEpisode]:
        if self._user_prompts is not None:
            if len(self._user_prompts) not in (1, B):
                raise ValueError(f"set_prompt got {len(self._user_prompts)} prompts for a batch of {B} envs")
            return self._user_prompts * (B if len(self._user_prompts) == 1 else 1)
        bank = self._inference_bank()
        tasks = batch.get("task")
        if isinstance(tasks, str):
            tasks = [tasks] * B
        tasks = list(tasks) if tasks is not None else [None] * B
        prompts = []
        for text in tasks:
            if not text:
                text = self.config.prompt_task
            if not text:
                if len(bank.tasks) != 1:
                    raise PromptBankError(
                        f"the observation carries no task text and the prompt dataset has {len(bank.tasks)} tasks "
                        f"{bank.tasks}; set --policy.prompt_task or call policy.set_prompt(...)"
                    )
                text = bank.tasks[0]
            eps = bank.episodes_of_task(bank.task_index(text))
            if self.config.prompt_episode is not None:
                if self.config.prompt_episode not in eps:
                    raise PromptBankError(f"--policy.prompt_episode={self.config.prompt_episode} is not an episode "
                                          f"of task {text!r} (its episodes: {eps})")
                e = self.config.prompt_episode
            elif self.config.prompt_sampling == "random":
                e = int(eps[bank.rng.integers(len(eps))])
            else:
                e = eps[0]
            prompts.append(bank.get_episode(e))
        return prompts

    def _start_rollout(self, batch: dict[str, Any], B: int, device) -> None:
        self._cache = self.decoder.new_cache()
        if self.config.use_prompt:
            prompts = self._choose_prompts(batch, B)
            p = {k: v.to(device) for k, v in self.normalize(PromptBank.collate(prompts)).items()}
            p_obs, p_act, p_valid, _ = self._prompt_tokens(p)
            x = self._interleave(p_obs, p_act)
            valid = p_valid.repeat_interleave(2, dim=1)
            self._prompt_ep_len = torch.tensor([pr.episode_length for pr in prompts], device=device).float()
        else:
            x = torch.zeros(B, 0, self.config.d_model, device=device)
            valid = torch.zeros(B, 0, dtype=torch.bool, device=device)
            self._prompt_ep_len = torch.full((B,), 100.0, device=device)  # nominal length for timestamps
        pos = self._positions(valid) if x.shape[1] else torch.zeros(B, 0, dtype=torch.long, device=device)
        self._hist = {"x": x, "valid": valid, "pos": pos, "prompt_len": x.shape[1]}
        self._next_pos = valid.long().sum(1)
        if x.shape[1]:
            self.decoder(x, pos, valid, cache=self._cache)

    def _action_token(self, action: Tensor) -> Tensor:
        """Token of the executed (normalised) action ``(B, A)`` at step ``self._step - 1``."""
        L = self._chunk_len
        if self._act_window is None:
            self._act_window = deque([action] * L, maxlen=L)
        else:
            self._act_window.append(action)
        window = torch.stack(list(self._act_window), dim=1)  # (B, L, A), ending at this action
        t = torch.arange(self._step - L, self._step, device=action.device).clamp(min=0).float()
        ts = (t[None] / (self._prompt_ep_len - 1).clamp(min=1)[:, None]).clamp(max=1.0)
        # encode(): embeddings only, no loss/metric/reconstruction bookkeeping (same embeddings as forward).
        return self.action_proj(self.tokenizer.encode(window, ts)[:, 0])

    def _append(self, new: Tensor) -> Tensor:
        """Append new tokens ``(B, k, D)`` (all valid) to the context; returns their decoder outputs."""
        B, k, _ = new.shape
        if self._hist["x"].shape[1] + k > self.config.max_seq_len:
            self._drop_old_query_steps(k)
        pos = self._next_pos[:, None] + torch.arange(k, device=new.device)[None]
        valid = torch.ones(B, k, dtype=torch.bool, device=new.device)
        out = self.decoder(new, pos, valid, cache=self._cache)
        self._hist = {"x": torch.cat([self._hist["x"], new], 1), "valid": torch.cat([self._hist["valid"], valid], 1),
                      "pos": torch.cat([self._hist["pos"], pos], 1), "prompt_len": self._hist["prompt_len"]}
        self._next_pos = self._next_pos + k
        return out

    def _drop_old_query_steps(self, k: int) -> None:
        """Make room: drop the oldest half of the query steps (whole (o, a) pairs), keep the prompt, rebuild."""
        P = self._hist["prompt_len"]
        q = self._hist["x"].shape[1] - P  # query tokens: o1, a1, o2, a2, ..., o_t (, a_t)
        pairs = q // 2
        need = P + q + k - self.config.max_seq_len
        n_drop = max(pairs // 2, (need + 1) // 2)
        if n_drop > pairs or n_drop == 0:
            raise ValueError(
                f"the prompt has {P} tokens and max_seq_len={self.config.max_seq_len} leaves no room for the query: "
                "raise --policy.max_seq_len or lower --policy.max_prompt_steps"
            )
        drop = 2 * n_drop
        keep = torch.cat([torch.arange(P), torch.arange(P + drop, P + q)]).to(self._hist["x"].device)
        x, valid = self._hist["x"][:, keep], self._hist["valid"][:, keep]
        pos = self._positions(valid)
        logger.info("context full (%d tokens): dropped the oldest %d query tokens, rebuilt the KV cache",
                    P + q, drop)
        self._cache = self.decoder.new_cache()
        self.decoder(x, pos, valid, cache=self._cache)
        self._hist = {"x": x, "valid": valid, "pos": pos, "prompt_len": P}
        self._next_pos = valid.long().sum(1)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """Normalised action chunk ``(B, chunk_size, A)`` for the current observation.

        Stateful (the context grows): appends the previous action token (the action returned by the last
        ``select_action``, or the first action of the last chunk) and this observation's token.
        """
        if self.training:  # walking ~1000 modules every step costs ~0.25 ms; lerobot-eval is in eval mode already
            self.eval()
        obs = {k: batch[k] for k in self.obs_encoder.keys if k in batch}
        if len(obs) != len(self.obs_encoder.keys):
            missing = sorted(set(self.obs_encoder.keys) - set(obs))
            raise ObservationShapeError(f"observation is missing {missing}; the policy needs {self.obs_encoder.keys}")
        first = next(iter(obs.values()))
        B, device = first.shape[0], first.device
        if self._cache is not None and self._next_pos.shape[0] != B:
            raise ValueError(f"batch size changed from {self._next_pos.shape[0]} to {B} mid-rollout; call reset()")
        if self._cache is None:
            self._start_rollout(batch, B, device)
        new = [self.obs_encoder(obs, lead=1)[:, None]]
        if self._last_action is not None:
            new.insert(0, self._action_token(self._last_action)[:, None])
        out = self._append(torch.cat(new, dim=1))
        self._last_out = out[:, -1]
        self._step += 1
        chunk = self.head(out[:, -1]).view(B, self.config.chunk_size, self.action_dim)
        self._last_action = chunk[:, 0]
        return chunk

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """One normalised action ``(B, A)`` per call (temporal ensemble or chunk queue)."""
        chunk = self.predict_action_chunk(batch)
        if self._ensembler is not None:
            action = self._ensembler.update(chunk)
        else:
            if len(self._action_queue) == 0:
                self._action_queue.extend(chunk[:, : self.config.n_action_steps].transpose(0, 1))
            action = self._action_queue.popleft()
        self._last_action = action
        return action

    def recompute_last_output(self) -> Tensor:
        """Decoder output at the newest token from a FULL pass over the stored context (no cache):
        the reference the KV-cache path is tested against."""
        h = self._hist
        return self.decoder(h["x"], h["pos"], h["valid"])[:, -1]

