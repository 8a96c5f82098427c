"""Setting up an action tokenizer inside a policy, the same way for ``icrt_histat`` and ``act_histat``:
fitting dataset-dependent state (FAST's BPE vocabulary, binning's edges) on the normalised training actions,
once, and the tokenizer's own optimizer group."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import torch
from torch import nn

from lerobot.configs.types import FeatureType, NormalizationMode

from lerobot_histat.tokenizers.base import ActionTokenizer

logger = logging.getLogger(__name__)
ACTION = "action"


def fit_if_needed(tokenizer: ActionTokenizer, config, dataset_meta, stats: dict[str, dict[str, Any]] | None) -> bool:
    """Fit the tokenizer when it needs fitting, was not fitted, a training dataset is given and no checkpoint
    is being loaded (a checkpoint brings its fitted state in its weights: loading never reads a dataset).
    Returns whether it fitted."""
    if not tokenizer.requires_fit or tokenizer.is_fitted or dataset_meta is None or config.pretrained_path:
        return False
    fit_on_dataset(tokenizer, config, dataset_meta, stats if stats is not None else dataset_meta.stats)
    return True


def fit_on_dataset(tokenizer: ActionTokenizer, config, meta, stats: dict[str, dict[str, Any]] | None) -> None:
    """Fit on every action of the dataset, normalised as LeRobot's pre-processor normalises them (same
    statistics, same mapping, same code). All episodes are used, also under ``--dataset.episodes`` (the
    metadata does not say which ones lerobot-train selected)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.processor import NormalizerProcessorStep, TransitionKey
    from lerobot.processor.converters import create_transition

    mode = config.normalization_mapping.get(FeatureType.ACTION.value, NormalizationMode.IDENTITY)
    if mode is not NormalizationMode.IDENTITY and (not stats or ACTION not in stats):
        raise ValueError(
            f"cannot fit the {config.tokenizer.type!r} tokenizer: dataset {meta.repo_id!r} has no statistics for "
            "'action'; compute them (LeRobot writes meta/stats.json when recording) or pass dataset_stats=..."
        )
    hf = LeRobotDataset(meta.repo_id, root=meta.root).hf_dataset.select_columns([ACTION, "episode_index"])
    cols = hf.with_format("numpy")[:]
    actions = torch.from_numpy(np.asarray(cols[ACTION], dtype=np.float32))
    episodes = torch.from_numpy(np.asarray(cols["episode_index"], dtype=np.int64))
    normalizer = NormalizerProcessorStep(features={ACTION: config.action_feature},
                                         norm_map=config.normalization_mapping,
                                         stats={ACTION: stats[ACTION]} if stats and ACTION in stats else {})
    actions = normalizer(create_transition(action=actions))[TransitionKey.ACTION]
    logger.info("fitting tokenizer %s on %d normalised training actions", config.tokenizer.type, len(actions))
    tokenizer.fit(actions, episodes)


def with_tokenizer_group(groups: list[dict], tokenizer: nn.Module, config) -> list[dict]:
    """``groups`` without the tokenizer's parameters, plus one group of them with the tokenizer's own lr and
    weight decay (``tokenizer_lr``, ``tokenizer_weight_decay``: LipVQ-VAE's 1e-3, 1e-4)."""
    tok = [p for p in tokenizer.parameters() if p.requires_grad]
    ids = {id(p) for p in tok}
    out = [{**g, "params": [p for p in g["params"] if id(p) not in ids]} for g in groups]
    if tok:
        out.append({"params": tok, "lr": config.tokenizer_lr, "weight_decay": config.tokenizer_weight_decay})
    return out
