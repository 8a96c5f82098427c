"""``act_histat``: LeRobot's ACT with its cVAE action encoder replaced by an action tokenizer.

The paper's ManiSkill table ("ACT + Bin/FAST/VQ-VAE/LFQ-VAE/LipVQ-VAE/HiST-AT") says only "we modify the
cVAE-based encoder in ACT with different action tokenizers" (Sec. IV, "Results on ManiSkill"), with
S = 30 actions per sequence on ManiSkill (IV-A). Neither it nor LipVQ-VAE's released code (andvg3/LipVQ-VAE:
``robomimic/algo/act.py`` runs the stock ``act`` submodule, tonyzhaozh/act ``detr/models/detr_vae.py``,
cVAE + KL weight 20, no tokenizer) says what the decoder reads at inference. This module fixes it:

What replaces what (LeRobot ACT -> act_histat):

====================================  ==============================================================
ACT (``use_vae=True``)                act_histat
====================================  ==============================================================
cVAE encoder input ``[CLS, state,     ``[CLS, state, e_1..e_S]`` with ``e_i = Linear(tokenizer(a)_i)``:
Linear(a_1..a_S)]``                   the tokenizer's per-action embedding (HiST-AT: Q^A) of the S =
                                      ``chunk_size`` most recent EXECUTED actions ``a_{t-S}..a_{t-1}``
                                      (positions before the episode start are masked)
z from the S TARGET actions in        z from the S PAST actions in both phases: dataset frames
training, z = 0 at inference          ``t-S..t-1`` in training, the actions ``select_action``
                                      returned in this episode at inference
``ACTEncoder`` (n_vae_encoder_layers) the same ``ACTEncoder`` class and size, reused
CLS -> (mu, log sigma^2) -> sample z  CLS -> Linear -> z (deterministic, ``latent_dim``)
``kl_weight * KL(q(z) || N(0, I))``   the tokenizer's own loss (reconstruction + VQ/commitment
                                      [+ temporal] terms with their lambdas), added with weight 1
z -> encoder_latent_input_proj ->     unchanged: z enters ACT's transformer through the same
ACT transformer -> L1 on the chunk    projection; L1 on the chunk unchanged
====================================  ==============================================================

Why the past actions, not the target chunk. ACT's cVAE can read the targets in training only because
the KL term pulls its posterior to N(0, I), so z = 0 (the prior mean) is in-distribution at inference.
A tokenizer has no prior: its codes of the target chunk carry the chunk nearly losslessly, so a decoder
trained on them learns to copy, and at inference there is nothing to put in their place (z = 0 is not a
code). The actions the policy has already executed exist in both phases and have the same
distribution, which is also how the paper's main setting uses the tokenizer (ICRT+tokenizer embeds the
actions of the context -- prompt and past steps -- never the ones it predicts; LipVQ-VAE's
``robomimic/models/obs_nets.py`` tokenizes the prompt actions). The sequence length is S =
``chunk_size`` exactly as the cVAE encoder read S actions.

Training signal (as LipVQ-VAE: ``robomimic/models/vq_vae/backbone.py`` returns the quantised latent
detached to the transformer; ``robomimic/algo/icl.py`` steps the tokenizer with its own AdamW, lr 1e-3 /
wd 1e-4, in the same training step): with ``detach_action_tokens`` the L1
loss trains the ACT transformer, the latent pooling and the projections; the tokenizer's loss trains
only the tokenizer. The two sets of parameters are disjoint, so the tokenizer loss needs no extra
weight. ``mlp``/``bin``/``fast`` have no self-supervised loss for their embeddings and are trained by
the L1 loss (not detached). Tokenizers with dataset-fitted state (``bin``, ``fast``) are fitted on the
training dataset's actions normalised exactly as LeRobot's pre-processor normalises them.

Reuse of LeRobot's ACT: :class:`ACTHistatPolicy` subclasses ``ACTPolicy`` (queue, temporal ensembling,
L1 loss, backbone param group), the model is LeRobot's ``ACT`` built with ``use_vae=False`` and our
latent enters it through a forward pre-hook on ``model.encoder_latent_input_proj``, the layer ACT feeds
its zero latent to -- the one place a different z can enter without copying ``ACT.forward``.

At inference the history is what ``select_action`` returned (normalised). Code that executes other
actions (or whole chunks from ``predict_action_chunk``) reports them with :meth:`record_executed_action`.
"""

from __future__ import annotations

import contextlib
import logging
from typing import Any

import torch
from torch import Tensor, nn

from lerobot.policies.act.modeling_act import ACTEncoder, ACTPolicy, create_sinusoidal_pos_embedding
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_histat.compat import act_latent_input_layer, missing_internal_error
from lerobot_histat.datasets.episode_progress import EpisodeTable
from lerobot_histat.policies.act_histat.configuration_act_histat import ACTHistatConfig
from lerobot_histat.policies.config_utils import check_config_class, check_dataset_features
from lerobot_histat.policies.observation_checks import check_observation
from lerobot_histat.policies.model_card import PolicyCardSpec, build_model_card
from lerobot_histat.policies.tokenizer_setup import fit_if_needed, with_tokenizer_group
from lerobot_histat.tokenizers.base import ActionTokenizer, TokenizerOutput, make_tokenizer

logger = logging.getLogger(__name__)


class TokenizerLatentEncoder(nn.Module):
    """ACT's cVAE encoder with the action projection replaced by a tokenizer and no sampling.

    ``[CLS, Linear(state), Linear(tokenizer embeddings of S actions)]`` -> ``ACTEncoder`` (padded actions
    masked) -> CLS output -> Linear -> ``z`` ``(B, latent_dim)``.
    """

    def __init__(self, config: ACTHistatConfig):
        super().__init__()
        self.config = config
        self.tokenizer: ActionTokenizer = make_tokenizer(config.tokenizer)
        d = config.dim_model
        self.cls_embed = nn.Embedding(1, d)
        self.state_proj = nn.Linear(config.robot_state_feature.shape[0], d)
        self.token_proj = nn.Linear(self.tokenizer.embedding_dim, d)
        self.encoder = ACTEncoder(config, is_vae_encoder=True)
        self.latent_proj = nn.Linear(d, config.latent_dim)
        # (S + 2, 1, D), sequence-first as ACTEncoder wants; deterministic, so not saved.
        pos = create_sinusoidal_pos_embedding(config.chunk_size + 2, d).unsqueeze(1)
        self.register_buffer("pos_embed", pos, persistent=False)

    def forward(self, actions: Tensor, is_pad: Tensor, state: Tensor, timestamps: Tensor | None = None,
                with_losses: bool = True) -> tuple[Tensor, TokenizerOutput | None]:
        """``actions (B, S, A)`` normalised, ``is_pad (B, S)`` -> ``z (B, latent_dim)`` and the tokenizer
        output (losses/metrics; ``None`` with ``with_losses=False``, the inference path)."""
        if with_losses:
            out = self.tokenizer(actions, timestamps, is_pad)
            emb = out.embeddings
        else:
            out, emb = None, self.tokenizer.encode(actions)
        if self.config.detach_action_tokens:
            emb = emb.detach()
        b = actions.shape[0]
        tokens = torch.cat([self.cls_embed.weight.expand(b, 1, -1), self.state_proj(state)[:, None],
                            self.token_proj(emb)], dim=1)
        mask = torch.cat([torch.zeros(b, 2, dtype=torch.bool, device=is_pad.device), is_pad.bool()], dim=1)
        h = self.encoder(tokens.transpose(0, 1), pos_embed=self.pos_embed, key_padding_mask=mask)
        return self.latent_proj(h[0]), out


class ACTHistatPolicy(ACTPolicy):
    """LeRobot ACT whose latent ``z`` comes from an action tokenizer; see the module docstring."""

    config_class = ACTHistatConfig
    name = "act_histat"

    def __init__(self, config: ACTHistatConfig, dataset_stats: dict[str, dict[str, Any]] | None = None,
                 dataset_meta=None, **kwargs):
        check_config_class(self, config, ACTHistatConfig)
        self._build_act(config)  # validate_features, LeRobot's ACT model without the cVAE, reset()
        if dataset_meta is not None:
            check_dataset_features(self.config, dataset_meta)
        self.action_encoder = TokenizerLatentEncoder(config)
        self._pending_latent: Tensor | None = None
        self._latent_fed = False
        act_latent_input_layer(self.model).register_forward_pre_hook(self._feed_latent)

        # The training dataset's episodes, for the tokenizer's timestamps (not saved: loading needs no dataset).
        self.episodes = EpisodeTable.from_meta(dataset_meta) if dataset_meta is not None else None
        fit_if_needed(self.tokenizer, config, dataset_meta, dataset_stats)

    @property
    def tokenizer(self) -> ActionTokenizer:
        return self.action_encoder.tokenizer

    def _build_act(self, config: ACTHistatConfig) -> None:
        """LeRobot ACT's constructor, which downloads the camera backbone's ImageNet weights
        (``pretrained_backbone_weights``). Loading a checkpoint skips the download (its weights replace them);
        a download that fails (offline) is an error naming the option to change."""
        weights = config.pretrained_backbone_weights
        if config.pretrained_path and weights is not None:
            config.pretrained_backbone_weights = None
        try:
            super().__init__(config)
        except OSError as e:  # urllib.error.URLError, socket errors, an unwritable torch cache
            if weights is None or config.pretrained_path:
                raise
            raise RuntimeError(
                f"act_histat: could not fetch the camera backbone's pretrained weights {weights!r} "
                f"({type(e).__name__}: {e}); is this machine offline? Train with "
                "--policy.pretrained_backbone_weights=null (the backbone then learns from scratch, as icrt_histat's "
                "does by default), or put the weights in torch's cache ($TORCH_HOME/hub/checkpoints) first"
            ) from e
        finally:
            config.pretrained_backbone_weights = weights

    def get_optim_params(self) -> list[dict]:
        """ACT's groups (everything / camera backbone) minus the tokenizer, which gets its own group."""
        return with_tokenizer_group(super().get_optim_params(), self.tokenizer, self.config)

    def generate_model_card(self, dataset_repo_id, model_type, license, tags, cfg=None, dataset_meta=None):
        """Hub README naming the policy, the tokenizer and the dataset (rendered offline)."""
        return build_model_card(self.config, dataset_repo_id, ACT_HISTAT_CARD, cfg=cfg,
                                dataset_meta=dataset_meta, license=license, tags=tags)

    # -- the latent ----------------------------------------------------------------------------------
    def _feed_latent(self, module: nn.Module, args: tuple) -> tuple:
        """Forward pre-hook of ``model.encoder_latent_input_proj``: ACT (use_vae=False) passes zeros
        ``(B, latent_dim)``; we pass the tokenizer latent instead."""
        if self._pending_latent is None:
            raise RuntimeError(
                "ACTHistatPolicy.model was called without a tokenizer latent; call the policy's forward, "
                "select_action or predict_action_chunk instead of policy.model(...)"
            )
        if args[0].shape != self._pending_latent.shape:
            raise missing_internal_error(
                f"ACT latent of shape (batch, latent_dim) = {tuple(self._pending_latent.shape)} fed to "
                f"encoder_latent_input_proj (it fed {tuple(args[0].shape)})"
            )
        self._latent_fed = True
        return (self._pending_latent.to(args[0].dtype),)

    @contextlib.contextmanager
    def _latent(self, z: Tensor):
        """Run LeRobot's ACT with ``z`` as its latent; refuse to go on if ACT never asked for it."""
        self._pending_latent, self._latent_fed = z, False
        try:
            yield
        finally:
            self._pending_latent = None
        if not self._latent_fed:  # an ACT that no longer feeds its latent through this layer
            raise missing_internal_error("ACT.forward applying encoder_latent_input_proj to its (zero) latent")

    def _history_timestamps(self, batch: dict[str, Tensor]) -> Tensor | None:
        """``frame_index / (episode_length - 1)`` of the S history actions (HiST-AT's temporal targets).

        LeRobot's pre-processor keeps ``index`` and ``episode_index``; the frame index is ``index`` minus
        the episode's first index in the training dataset. ``None`` when that is unknown."""
        if "episode_index" not in batch or "index" not in batch or self.episodes is None:
            return None
        offsets = torch.arange(-self.config.chunk_size, 0)
        try:  # window_progress checks the episodes itself: no second lookup on every training step
            progress = self.episodes.window_progress(batch["episode_index"], batch["index"], offsets)
        except KeyError:  # a batch from another dataset than the one the policy was built from
            return None
        return progress.to(batch[ACTION].device)

    # -- input checks --------------------------------------------------------------------------------
    def _check_observation(self, batch: dict[str, Tensor]) -> None:
        check_observation({k: ft.shape for k, ft in self.config.input_features.items()}, batch, lead=1)

    # -- training ------------------------------------------------------------------------------------
    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        s = self.config.chunk_size
        actions = batch[ACTION]
        if actions.ndim != 3 or actions.shape[1] != 2 * s:
            raise ValueError(
                f"batch['action'] must have shape (B, {2 * s}, A): {s} past actions for the tokenizer then {s} "
                f"targets (config.action_delta_indices), got {tuple(actions.shape)}; train through lerobot-train "
                "or build delta_timestamps from config.action_delta_indices"
            )
        self._check_observation(batch)
        pad = batch.get("action_is_pad")
        if pad is None:
            pad = torch.zeros(actions.shape[:2], dtype=torch.bool, device=actions.device)
        ts = self._history_timestamps(batch)
        z, tok = self.action_encoder(actions[:, :s], pad[:, :s], batch[OBS_STATE], ts)
        with self._latent(z):
            l1, info = super().forward({**batch, ACTION: actions[:, s:], "action_is_pad": pad[:, s:]})
        loss = l1 + tok.loss
        info["tokenizer_loss"] = float(tok.loss.detach())
        info.update({f"tok_{k}": float(v.detach()) for k, v in tok.losses.items()})
        info.update({f"tok_{k}": float(v) for k, v in tok.metrics.items()})
        info["loss"] = float(loss.detach())
        return loss, info

    # -- inference -----------------------------------------------------------------------------------
    def reset(self) -> None:
        """Clear the action queue / temporal ensemble and the executed-action history."""
        super().reset()
        self._history = None
        self._n_executed = 0

    @torch.no_grad()
    def record_executed_action(self, action: Tensor) -> None:
        """Append the executed action ``(B, A)`` (normalised, as ``select_action`` returns it) to the
        history the tokenizer reads. ``select_action`` calls this itself."""
        if action.ndim != 2 or action.shape[1] != self.config.action_feature.shape[0]:
            raise ValueError(f"record_executed_action expects (batch, {self.config.action_feature.shape[0]}), "
                             f"got {tuple(action.shape)}")
        if self._history is None:
            self._history = action.new_zeros(action.shape[0], self.config.chunk_size, action.shape[1])
        elif self._history.shape[0] != action.shape[0]:
            raise ValueError(f"batch size changed from {self._history.shape[0]} to {action.shape[0]} "
                             "mid-rollout; call policy.reset() between rollouts")
        self._history = torch.cat([self._history[:, 1:], action[:, None].to(self._history)], dim=1)
        self._n_executed += 1

    def _history_batch(self, b: int, device) -> tuple[Tensor, Tensor]:
        s, a = self.config.chunk_size, self.config.action_feature.shape[0]
        if self._history is None:
            hist = torch.zeros(b, s, a, device=device)
        elif self._history.shape[0] != b:
            raise ValueError(f"batch size changed from {self._history.shape[0]} to {b} mid-rollout; call "
                             "policy.reset() between rollouts")
        else:
            hist = self._history.to(device)
        n_pad = s - min(self._n_executed, s)
        pad = (torch.arange(s, device=device) < n_pad).expand(b, s)
        return hist, pad

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """Normalised chunk ``(B, chunk_size, A)`` conditioned on the executed-action history."""
        self.eval()
        self._check_observation(batch)
        state = batch[OBS_STATE]
        hist, pad = self._history_batch(state.shape[0], state.device)
        z, _ = self.action_encoder(hist, pad, state, with_losses=False)
        with self._latent(z):
            return super().predict_action_chunk(batch)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """One normalised action ``(B, A)`` (ACT's queue or temporal ensemble); it joins the history."""
        action = super().select_action(batch)
        self.record_executed_action(action)
        return action


# What the Hub card says about this policy (lerobot_histat.policies.model_card renders it).
ACT_HISTAT_CARD = PolicyCardSpec(
    policy_type="act_histat",
    title="ACT with the {tokenizer} action tokenizer",
    summary=(
        "This is **ACT** (Action Chunking Transformer, Zhao et al. 2023, as implemented in LeRobot) whose "
        "cVAE action encoder is replaced by the **`{tokenizer}`** action tokenizer: {tokenizer_description}. "
        "It is the \"ACT + tokenizer\" setting of the HiST-AT paper's ManiSkill experiments "
        "(LeRobot policy type `act_histat`, from the `lerobot_policy_icrt_histat` plugin)."
    ),
    sections=(
        ("Action latent", (
            "ACT's cVAE encodes the *target* chunk into a latent `z` in training and uses `z = 0` at "
            "inference. Here the tokenizer embeds the `chunk_size` most recently **executed** actions "
            "(masked before the episode start), ACT's encoder transformer pools them into `z`, and `z` "
            "enters ACT's transformer exactly where the cVAE latent did, in training and at inference "
            "alike. The KL term is replaced by the tokenizer's own losses; the tokenizer has its own "
            "optimizer parameter group. `select_action` records each returned action; code that executes "
            "actions itself reports them with `policy.record_executed_action(action)`."
        )),
    ),
    architecture_fields=(
        "chunk_size", "n_action_steps", "dim_model", "n_heads", "dim_feedforward", "n_encoder_layers",
        "n_decoder_layers", "n_vae_encoder_layers", "latent_dim", "dropout", "detach_action_tokens",
        "tokenizer_lr", "tokenizer_weight_decay", "temporal_ensemble_coeff", "vision_backbone",
    ),
    python_class=("lerobot_histat.policies.act_histat", "ACTHistatPolicy"),
    tags=("act", "action-chunking"),
    citation=(
        "HiST-AT: *A Hierarchical Spatiotemporal Action Tokenizer for In-Context Imitation Learning in "
        "Robotics*. ACT: Zhao et al., *Learning Fine-Grained Bimanual Manipulation with Low-Cost "
        "Hardware*, RSS 2023."
    ),
)
