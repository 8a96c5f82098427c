"""Helpers both policy configs share."""

from __future__ import annotations

import logging

from lerobot.configs import NormalizationMode

from lerobot_histat.tokenizers.base import TokenizerConfig

logger = logging.getLogger(__name__)


def default_tokenizer() -> TokenizerConfig:
    """HiST-AT's config, resolved at instance creation (importing the package registers the seven tokenizer
    configs as draccus choices)."""
    import lerobot_histat.tokenizers  # noqa: F401

    return TokenizerConfig.get_choice_class("histat")()


def normalize_every_input() -> dict[str, NormalizationMode]:
    """Mean/std for every feature type both policies read, ``ENV`` included. LeRobot's normaliser leaves a
    type the mapping does not name raw, and ACT's own mapping has no ``ENV``: object poses in metres would
    then reach the model unnormalised (docs/policies.md)."""
    return {key: NormalizationMode.MEAN_STD for key in ("VISUAL", "STATE", "ENV", "ACTION")}


def invalid_config(policy_type: str, message: str) -> None:
    """Refuse a config. draccus (LeRobot's CLI parser) replaces the exception text with "Couldn't
    instantiate class ...", so the reason is also logged, which prints it above draccus's line."""
    logger.error("invalid %s config: %s", policy_type, message)
    raise ValueError(message)


def check_tokenizer_options(config) -> None:
    """The tokenizer options both policy configs share: the tokenizer's own optimizer group must be valid, and a
    tokenizer trained only by the policy loss (MLP) must not have its embeddings detached (they would stay at
    their initialisation)."""
    for name in ("tokenizer_lr", "tokenizer_weight_decay"):
        if getattr(config, name) < 0:
            invalid_config(config.type, f"--policy.{name} must be >= 0, got {getattr(config, name)}")
    if config.tokenizer.trained_by_policy and config.detach_action_tokens:
        logger.info("tokenizer %r is trained by the policy loss only: detach_action_tokens set to False",
                    config.tokenizer.type)
        config.detach_action_tokens = False


def sync_tokenizer_action_dim(config) -> None:
    """Give the tokenizer config the action size of the policy's action feature (known once the features are)
    and re-run the tokenizer config's own checks with it."""
    action_dim = config.action_feature.shape[0]
    if config.tokenizer.action_dim != action_dim:
        config.tokenizer.action_dim = action_dim
        post = getattr(config.tokenizer, "__post_init__", None)
        if callable(post):
            post()


def check_dataset_features(config, meta) -> None:
    """Refuse a dataset whose features do not match the policy config's (name and shape), before training."""
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_histat.policies.observation_checks import ObservationMismatchError

    feats = dataset_to_policy_features(meta.features)
    for key, ft in {**config.input_features, **config.output_features}.items():
        if key not in feats:
            raise ObservationMismatchError(
                f"the policy config has feature {key!r} but the dataset {meta.repo_id!r} does not (it has "
                f"{sorted(feats)}); train with a matching dataset or clear --policy.input_features"
            )
        if tuple(feats[key].shape) != tuple(ft.shape):
            raise ObservationMismatchError(
                f"feature {key!r} has shape {tuple(feats[key].shape)} in dataset {meta.repo_id!r} but "
                f"{tuple(ft.shape)} in the policy config; they must match (resize the data or retrain)"
            )


def check_config_class(policy, config, config_class) -> None:
    """``from_pretrained`` builds the config from config.json's "type" and hands it over unchecked: refuse a
    config of another policy type, naming the class that loads it."""
    if not isinstance(config, config_class):
        other = getattr(config, "type", "?")
        raise TypeError(
            f"{type(policy).__name__} needs an {config_class.__name__} (policy type {policy.name!r}), got "
            f"{type(config).__name__} (policy type {other!r}); load that checkpoint with its own class: "
            f"lerobot.policies.factory.get_policy_class({other!r}).from_pretrained(path)"
        )


ENV_STATE_KEY = "observation.environment_state"


def leave_out_env_state(config) -> None:
    """``--policy.use_env_state=false``: the simulator's privileged state (object poses) is left out of the
    inputs, so the policy reads only cameras and proprioception, as on a real robot. Removed from
    ``input_features`` (saved with the checkpoint), so neither the model nor its prompts ever read it."""
    kept = list(getattr(config, "env_state_kept", None) or [])
    if kept and config.use_env_state:
        raise ValueError(f"--policy.env_state_kept={kept} names the parts of {ENV_STATE_KEY} a policy keeps when "
                         "--policy.use_env_state=false; with use_env_state=true it reads all of it. Set "
                         "--policy.use_env_state=false or drop --policy.env_state_kept")
    if config.use_env_state or not config.input_features or ENV_STATE_KEY not in config.input_features:
        return
    if kept:  # the feature stays; the model reads only the kept features (resolve_env_state_kept)
        logger.info("%s left out of the inputs except %s (--policy.env_state_kept)", ENV_STATE_KEY, kept)
        return
    config.input_features = {k: v for k, v in config.input_features.items() if k != ENV_STATE_KEY}
    logger.info("%s left out of the inputs (--policy.use_env_state=false): the policy reads %s", ENV_STATE_KEY,
                sorted(config.input_features))
    if not any(k.startswith("observation.images.") for k in config.input_features):
        logger.warning("--policy.use_env_state=false and no camera among the inputs: the policy sees only "
                       "proprioception, which cannot locate objects")


def resolve_env_state_kept(kept: list[str], names: list[str] | None) -> list[int]:
    """Indices of the features of ``observation.environment_state`` that ``--policy.env_state_kept`` names:
    a feature is kept when its name equals an entry or starts with the entry and ``_`` (``goal_pos`` keeps
    ``goal_pos_x``, ``goal_pos_y``, ``goal_pos_z``). Why: a task's goal that no camera shows (ManiSkill hides
    PickCube's goal marker from its cameras; its own RGB baselines keep ``goal_pos`` in the state)."""
    if not names:
        raise ValueError(f"--policy.env_state_kept={kept} selects features of {ENV_STATE_KEY} by name, but the "
                         "dataset gives that feature no names; record it with names (meta/info.json "
                         "'features' -> 'names') or drop --policy.env_state_kept")
    index, unmatched = [], []
    for entry in kept:
        hits = [i for i, n in enumerate(names) if n == entry or n.startswith(entry + "_")]
        (index.extend(hits) if hits else unmatched.append(entry))
    if unmatched:
        raise ValueError(f"--policy.env_state_kept: {unmatched} match no feature of {ENV_STATE_KEY}; its features "
                         f"are {list(names)}")
    return sorted(set(index))
