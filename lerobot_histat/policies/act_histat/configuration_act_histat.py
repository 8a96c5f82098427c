"""Configuration of ``act_histat``: LeRobot's ACT with its cVAE action encoder replaced by an action tokenizer.

The config IS LeRobot's :class:`~lerobot.policies.act.configuration_act.ACTConfig` (subclassed): every ACT
option keeps its name, default and meaning (``--policy.chunk_size``, ``dim_model``, ``n_encoder_layers``,
``optimizer_lr``, ``temporal_ensemble_coeff``, ...), so a run differs from ``--policy.type=act`` only in
the action encoder. What changes (see ``modeling_act_histat`` for the full "what replaces what"):

- ``tokenizer`` (new): ``--policy.tokenizer.type=histat|lipvq|vq|lfq|fast|bin|mlp``; it reads the
  ``chunk_size`` most recent executed actions (the paper's S: 30 on ManiSkill, 16 on RoboCasa);
- ``n_vae_encoder_layers`` / ``latent_dim`` keep their ACT meaning for the transformer that pools the
  tokenizer's per-action embeddings into the latent ``z``;
- ``use_vae`` must stay False and ``kl_weight`` 0: there is no variational posterior and no KL term (the
  tokenizer's own losses take its place); ``--policy.type=act`` is the cVAE baseline;
- ``detach_action_tokens``, ``tokenizer_lr``, ``tokenizer_weight_decay`` (new): as in LipVQ-VAE, the
  tokenizer is trained by its own losses in its own AdamW param group (lr 1e-3, wd 1e-4);
- ``normalization_mapping`` (new default): ACT's VISUAL/STATE/ACTION plus ``ENV`` (mean/std). LeRobot's
  ``NormalizerProcessorStep`` leaves a feature type the mapping does not name unnormalised, so with ACT's
  own mapping ``observation.environment_state`` (object and goal poses in metres on state-only tasks)
  reaches the model raw (docs/policies.md#act-env). A config or checkpoint that sets its own mapping keeps it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.policies.act.configuration_act import ACTConfig

from lerobot_histat.policies.config_utils import (
    check_tokenizer_options,
    default_tokenizer,
    invalid_config,
    leave_out_env_state,
    normalize_every_input,
    sync_tokenizer_action_dim,
)
from lerobot_histat.tokenizers.base import TokenizerConfig


def _invalid(message: str) -> None:
    invalid_config("act_histat", message)



@PreTrainedConfig.register_subclass("act_histat")
@dataclass
class ACTHistatConfig(ACTConfig):
    """ACT (Zhao et al. 2023) + a swappable action tokenizer in place of the cVAE encoder.

    Args (besides ACT's own, see ``ACTConfig``):
        tokenizer: the action tokenizer (``--policy.tokenizer.type=...``); ``tokenizer.action_dim`` is set
            from the dataset's ``action`` feature. Tokenizers that embed whole chunks (FAST) need
            ``chunk_size >= tokenizer.min_seq_len``.
        detach_action_tokens: stop the policy's L1 loss at the tokenizer's embeddings (LipVQ-VAE: the
            quantised latents are detached, the tokenizer learns from its own losses). Forced to False
            for tokenizers whose embeddings only the policy loss can train (``mlp``, ``bin``, ``fast``).
        tokenizer_lr, tokenizer_weight_decay: the tokenizer's AdamW param group (LipVQ-VAE: 1e-3, 1e-4).
        use_vae: must be False (kept only because ACT's model reads it).
        kl_weight: must be 0 (no KL term; the tokenizer's losses replace it).
        normalization_mapping: as ACT's, with ``ENV`` (``observation.environment_state``) normalised to
            mean/std too; ACT's own mapping has no ``ENV`` entry, which leaves that input raw.
        use_env_state: False leaves ``observation.environment_state`` out of the inputs (cameras and
            proprioception only, as on a real robot).
    """

    # ACT builds its model without the cVAE encoder when use_vae is False; act_histat supplies z itself.
    use_vae: bool = False
    kl_weight: float = 0.0

    # ACT's mapping + ENV: without an ENV entry LeRobot's normaliser passes observation.environment_state
    # through unchanged (NormalizationMode.IDENTITY); evidence: docs/policies.md#act-env.
    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=normalize_every_input)

    tokenizer: TokenizerConfig = field(default_factory=default_tokenizer)
    detach_action_tokens: bool = True
    tokenizer_lr: float = 1e-3
    tokenizer_weight_decay: float = 1e-4
    use_env_state: bool = True

    def __post_init__(self):
        super().__post_init__()
        if self.use_vae:
            _invalid("act_histat replaces ACT's cVAE encoder with the action tokenizer, so --policy.use_vae must "
                     "be false; for ACT with its cVAE use --policy.type=act")
        if self.kl_weight != 0:
            _invalid(f"act_histat has no KL term (the tokenizer's losses replace it) but --policy.kl_weight="
                     f"{self.kl_weight}; leave it at 0 (tokenizer loss weights are --policy.tokenizer.lambda_*)")
        if self.chunk_size < self.tokenizer.min_seq_len:
            _invalid(f"--policy.chunk_size={self.chunk_size} is shorter than the {self.tokenizer.min_seq_len} "
                     f"actions the {self.tokenizer.type!r} tokenizer embeds at once; raise --policy.chunk_size or "
                     "lower the tokenizer's chunk length (FAST: --policy.tokenizer.seq_len)")
        check_tokenizer_options(self)

    def validate_features(self) -> None:
        leave_out_env_state(self)
        super().validate_features()
        if self.robot_state_feature is None:
            # LeRobot's ACT model takes the latent's device from batch["observation.state"].
            raise ValueError(
                "act_histat (like LeRobot's ACT without its cVAE) needs an 'observation.state' input; the "
                f"inputs are {sorted(self.input_features or {})}"
            )
        if self.action_feature is None or len(self.action_feature.shape) != 1:
            raise ValueError(f"act_histat needs a 1-D 'action' output feature; got {self.output_features!r}")
        sync_tokenizer_action_dim(self)

    @property
    def action_delta_indices(self) -> list[int]:
        # chunk_size past actions (what the tokenizer reads) followed by ACT's chunk_size targets.
        return list(range(-self.chunk_size, self.chunk_size))
