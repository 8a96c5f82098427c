"""Helpers both policy configs share."""

from __future__ import annotations

import logging

from lerobot_histat.tokenizers.base import TokenizerConfig

logger = logging.getLogger(__name__)


def default_tokenizer() -> TokenizerConfig:
    """HiST-AT's config, resolved at instance creation (importing the package registers the seven tokenizer
    configs as draccus choices)."""
    import lerobot_histat.tokenizers  # noqa: F401

    return TokenizerConfig.get_choice_class("histat")()


def invalid_config(policy_type: str, message: str) -> None:
    """Refuse a config. draccus (LeRobot's CLI parser) replaces the exception text with "Couldn't
    instantiate class ...", so the reason is also logged, which prints it above draccus's line."""
    logger.error("invalid %s config: %s", policy_type, message)
    raise ValueError(message)
