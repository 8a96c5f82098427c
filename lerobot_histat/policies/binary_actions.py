"""Binary action dimensions (an open/close gripper command): found from the dataset's statistics, and snapped
to one of their two values before they reach the robot.

Why: a scripted expert (and a teleoperator's gripper button) commands the gripper as one of two values, but a
policy trained with an L1 or L2 loss, and then averaged over overlapping chunks (temporal ensembling),
outputs values in between at a switch: +0.3 where the demonstrations open to +1. A position-controlled
gripper then opens only part way, a state no demonstration shows, and the policy closes it again on the cube
it was releasing (measured on StackOrder; ``docs/in_context.md``). Snapping each such dimension to the nearer
of its two values executes the command the ensemble votes for.

Which dimensions are binary is read from LeRobot's dataset statistics alone (no pass over the data): a
variable bounded by [min, max] has variance at most ``(mean - min) * (max - mean)`` (the Bhatia-Davis
inequality), with equality exactly when every value is min or max.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from lerobot.configs.types import PipelineFeatureType, PolicyFeature
from lerobot.processor import PolicyAction, PolicyActionProcessorStep, ProcessorStepRegistry, UnnormalizerProcessorStep
from lerobot.utils.constants import ACTION

__all__ = ["SnapBinaryActionsStep", "add_binary_action_snap", "binary_action_levels", "snap_step_for"]

#: relative tolerance of the Bhatia-Davis equality (the statistics are float32, aggregated over episodes)
RTOL = 1e-3


def binary_action_levels(stats: dict[str, Any] | None, key: str = ACTION, rtol: float = RTOL) -> dict[int, tuple[float, float]]:
    """``{dim: (low, high)}`` of the dimensions of ``stats[key]`` (LeRobot's per-feature ``min``, ``max``,
    ``mean``, ``std``) whose every value is its min or its max; ``{}`` when the statistics lack any of them."""
    s = (stats or {}).get(key) or {}
    if not all(k in s for k in ("min", "max", "mean", "std")):
        return {}
    lo, hi, mean, std = (np.asarray(torch.as_tensor(s[k]).cpu(), dtype=np.float64).reshape(-1)
                         for k in ("min", "max", "mean", "std"))
    bound = (mean - lo) * (hi - mean)  # the largest variance a variable in [lo, hi] with this mean can have
    binary = (hi > lo) & (np.abs(std**2 - bound) <= rtol * np.maximum(bound, 1e-12))
    return {int(d): (float(lo[d]), float(hi[d])) for d in np.flatnonzero(binary)}


@ProcessorStepRegistry.register("snap_binary_actions")
@dataclass
class SnapBinaryActionsStep(PolicyActionProcessorStep):
    """Snaps each listed action dimension to ``low`` or ``high``, whichever is nearer (ties to ``high``). Runs
    on unnormalised actions, after LeRobot's unnormaliser; other dimensions pass through unchanged."""

    dims: list[int] = field(default_factory=list)
    low: list[float] = field(default_factory=list)
    high: list[float] = field(default_factory=list)

    def __post_init__(self):
        if not len(self.dims) == len(self.low) == len(self.high):
            raise ValueError(f"snap_binary_actions: dims {self.dims}, low {self.low} and high {self.high} must "
                             "have one entry per dimension")
        bad = [(d, lo, hi) for d, lo, hi in zip(self.dims, self.low, self.high, strict=True) if not lo < hi]
        if bad:
            raise ValueError(f"snap_binary_actions: each (dim, low, high) needs low < high, got {bad}")

    def action(self, action: PolicyAction) -> PolicyAction:
        if not self.dims:
            return action
        if max(self.dims) >= action.shape[-1]:
            raise ValueError(f"snap_binary_actions: dimension {max(self.dims)} does not exist in an action of "
                             f"{action.shape[-1]} dimensions; the step was built for another action space")
        out = action.clone()
        dims = torch.as_tensor(self.dims, device=action.device)
        low = torch.as_tensor(self.low, dtype=action.dtype, device=action.device)
        high = torch.as_tensor(self.high, dtype=action.dtype, device=action.device)
        values = out[..., dims]
        out[..., dims] = torch.where(values >= (low + high) / 2, high, low)
        return out

    def get_config(self) -> dict[str, Any]:
        return {"dims": list(self.dims), "low": list(self.low), "high": list(self.high)}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def snap_step_for(stats: dict[str, Any] | None) -> SnapBinaryActionsStep:
    """The step for the binary action dimensions these statistics show (none: a step that changes nothing)."""
    levels = binary_action_levels(stats)
    return SnapBinaryActionsStep(dims=list(levels), low=[lo for lo, _ in levels.values()],
                                 high=[hi for _, hi in levels.values()])


def add_binary_action_snap(postprocessor) -> SnapBinaryActionsStep:
    """Adds a :class:`SnapBinaryActionsStep` right after the unnormaliser of a loaded post-processor (e.g. a
    checkpoint trained without ``--policy.snap_binary_actions``), with the levels read from the unnormaliser's
    own statistics; returns the step (the one already there, if the pipeline has one)."""
    steps = list(postprocessor.steps)
    for step in steps:
        if isinstance(step, SnapBinaryActionsStep):
            return step
    where = next((i for i, s in enumerate(steps) if isinstance(s, UnnormalizerProcessorStep)), None)
    if where is None:
        raise ValueError("add_binary_action_snap: the post-processor has no UnnormalizerProcessorStep to read the "
                         "action statistics from (and to run after)")
    step = snap_step_for(steps[where].stats)
    steps.insert(where + 1, step)
    postprocessor.steps = steps
    return step
