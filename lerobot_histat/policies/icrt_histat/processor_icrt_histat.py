"""Pre/post-processors of ``icrt_histat`` (as ``lerobot/policies/act/processor_act.py``).

Pre: rename -> add batch dim -> device -> normalise ``observation.state``, ``observation.environment_state``,
cameras and ``action`` per ``config.normalization_mapping`` (MEAN_STD or MIN_MAX, LeRobot's
``NormalizerProcessorStep``). Images reach the policy as float tensors in [0, 1] (LeRobotDataset decodes
them so; lerobot-eval's ``preprocess_observation`` converts env uint8 frames the same way).
Post: unnormalise ``action`` -> CPU.

Prompts do not pass through this pipeline (the policy loads them itself); the policy keeps the same
statistics and normalises them with the same LeRobot code (``ICRTHistatPolicy.normalize``).
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from lerobot_histat.policies.icrt_histat.configuration_icrt_histat import ICRTHistatConfig


def make_icrt_histat_pre_post_processors(
    config: ICRTHistatConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    return make_default_pre_post_processors(config, dataset_stats, normalizer_device=config.device)
