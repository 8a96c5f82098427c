"""AdamW in one fused kernel: LeRobot's ``AdamWConfig`` with ``fused=True``.

LeRobot's ``adamw`` builds ``torch.optim.AdamW`` with PyTorch's default implementation, which on a CPU is a
Python loop over parameters (about 10 elementwise calls each), a visible share of a small policy's training
step. ``fused=True`` does the same update in one kernel per parameter group; the arithmetic is AdamW's
(tested against the loop to 1e-6). (evidence: docs/policies.md)
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from lerobot.optim import AdamWConfig, OptimizerConfig

__all__ = ["FusedAdamWConfig"]

# Devices whose parameters torch.optim.AdamW(fused=True) accepts.
_FUSED_DEVICES = ("cpu", "cuda", "mps", "xpu")


@OptimizerConfig.register_subclass("adamw_fused")
@dataclass
class FusedAdamWConfig(AdamWConfig):
    fused: bool = True

    def build(self, params) -> torch.optim.Optimizer:
        kwargs = asdict(self)
        kwargs.pop("grad_clip_norm")
        fused = kwargs.pop("fused")
        # Lists, not generators (a first pass would use them up); a group's params may be one tensor.
        params = [{**p, "params": _as_list(p["params"])} if isinstance(p, dict) else p for p in _as_list(params)]
        tensors = [t for p in params for t in (p["params"] if isinstance(p, dict) else [p])]
        if fused and not all(t.device.type in _FUSED_DEVICES and t.is_floating_point() for t in tensors):
            fused = False  # e.g. a backend without the fused kernel: the default loop, same arithmetic
        return torch.optim.AdamW(params, fused=fused or None, **kwargs)


def _as_list(params) -> list:
    return [params] if isinstance(params, torch.Tensor) else list(params)
