"""A checkpoint's loss on demonstrations it never trained on: the convergence measure of the paper's Table X.

``lerobot-train --dataset.eval_split`` can log an eval loss, but it holds the episodes out of the training
data (so the run trains on less than the runs it is compared with) and it reports the policy's total loss,
which for ``icrt_histat`` includes the tokenizer's own losses (different for every tokenizer). This measures
the action L1 alone (``l1_loss`` of the policy's ``forward``), on a separate dataset of demonstrations
recorded on validation seeds, with the checkpoint's own pre-processor (its statistics; prompts drawn from
the validation demonstrations themselves), on the same frames and prompts for every checkpoint.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

logger = logging.getLogger(__name__)

__all__ = ["validation_l1"]


def validation_l1(checkpoint: str | Path, root: str | Path, repo_id: str, *, batches: int = 8,
                  batch_size: int = 16, seed: int = 0, device: str = "cpu") -> dict[str, float]:
    """Mean action L1 (``l1``) and total loss (``loss``) of ``checkpoint`` over ``batches * batch_size`` frames of
    the LeRobotDataset at ``root`` (drawn with ``seed``: the same frames for every checkpoint of a run), as
    ``lerobot-train`` builds a batch (the policy's delta timestamps, its pre-processor); ``frames``: how many."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    from lerobot_histat.bench.loading import load_for_eval

    policy, pre, _ = load_for_eval(str(checkpoint), device)  # in eval mode: no training noise, no dropout
    cfg = policy.config
    if cfg.type == "icrt_histat" and getattr(cfg, "use_prompt", False):
        from lerobot_histat.policies.icrt_histat.processor_icrt_histat import find_context_step

        # prompts of the same task from the other validation demonstrations (not the training data)
        find_context_step(pre).use_dataset(repo_id, str(root))

    meta = LeRobotDatasetMetadata(repo_id, root=root)
    dataset = LeRobotDataset(repo_id, root=root, delta_timestamps=resolve_delta_timestamps(cfg, meta))
    n = min(batches * batch_size, len(dataset))
    if n == 0:
        raise ValueError(f"the validation dataset at {root} has no frames: record demonstrations into it first")
    frames = np.random.default_rng(seed).choice(len(dataset), size=n, replace=False)
    loader = torch.utils.data.DataLoader(torch.utils.data.Subset(dataset, frames.tolist()), batch_size=batch_size,
                                         shuffle=False, num_workers=0)
    torch.manual_seed(seed)  # anything the pre-processor or the policy draws (prompts) is the same every call
    l1_sum = loss_sum = 0.0
    with torch.no_grad():
        for batch in loader:
            for key in meta.camera_keys:  # as lerobot-train: uint8 frames to [0, 1]
                if key in batch and batch[key].dtype == torch.uint8:
                    batch[key] = batch[key].to(dtype=torch.float32) / 255.0
            b = len(batch["action"])
            loss, info = policy.forward(pre(batch))
            l1_sum += float(info.get("l1_loss", loss)) * b
            loss_sum += float(loss) * b
    return {"l1": l1_sum / n, "loss": loss_sum / n, "frames": n}
