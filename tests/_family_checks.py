"""Checks the in-context family tests share (not a test module: leading underscore)."""

from __future__ import annotations

import numpy as np


def assert_variants_observe_alike(a, b, seeds=(3, 4), steps: int = 5) -> None:
    """Two variants of one family reset with one seed give identical observations, and the same actions
    keep them identical: the task is hidden, so only a prompt can tell the variants apart. Different seeds
    give different layouts."""
    for seed in seeds:
        obs_a, _ = a.reset(seed=seed)
        obs_b, _ = b.reset(seed=seed)
        for key in ("agent_pos", "environment_state"):
            np.testing.assert_array_equal(obs_a[key], obs_b[key])
        rng = np.random.default_rng(seed)
        for _ in range(steps):
            act = rng.uniform(-1, 1, size=a.action_space.shape).astype(np.float32)
            obs_a, *_ = a.step(act)
            obs_b, *_ = b.step(act)
            np.testing.assert_array_equal(obs_a["environment_state"], obs_b["environment_state"])
    first, _ = a.reset(seed=seeds[0])
    other, _ = a.reset(seed=seeds[1])
    assert np.abs(first["environment_state"] - other["environment_state"]).max() > 0.01
