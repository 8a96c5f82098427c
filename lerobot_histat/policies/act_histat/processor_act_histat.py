"""Pre/post-processors of ``act_histat``: exactly LeRobot ACT's (``lerobot/policies/act/processor_act.py``).

Pre: rename -> add batch dim -> device -> normalise inputs and ``action`` per
``config.normalization_mapping``. Post: unnormalise ``action`` -> CPU. The tokenizer therefore sees
normalised actions, in training (the dataset's) and at inference (the policy's own outputs); the
dataset-fitted tokenizers (``bin``, ``fast``) are fitted on actions normalised the same way.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.policies.act.processor_act import make_act_pre_post_processors
from lerobot.processor import PolicyAction, PolicyProcessorPipeline

from lerobot_histat.policies.act_histat.configuration_act_histat import ACTHistatConfig


def make_act_histat_pre_post_processors(
    config: ACTHistatConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    return make_act_pre_post_processors(config, dataset_stats)
