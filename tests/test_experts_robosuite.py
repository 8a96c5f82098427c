"""Scripted robosuite experts: each solves a few seeds for Panda and UR5e, and episodes differ.

The 100-seed success rates are measured by ``python -m lerobot_histat.experts.evaluate`` and
committed in ``results/expert_success_robosuite.json``; here only a handful of seeds run.
"""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_histat.envs.robosuite import RobosuiteEnvConfig
from lerobot_histat.experts import make_expert


def _rollout(env, expert, seed: int, rng_seed: int | None = None) -> tuple[bool, np.ndarray]:
    env.reset(seed=seed)
    expert.reset(env, np.random.default_rng(seed if rng_seed is None else rng_seed))
    actions = []
    info = {"is_success": False}
    for _ in range(env.cfg.episode_length):
        action = expert.act(env)
        assert action.dtype == np.float32 and action.shape == env.action_space.shape
        assert env.action_space.contains(action)
        actions.append(action)
        _, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    return bool(info["is_success"]), np.stack(actions)


@pytest.mark.parametrize("robot", ["Panda", "UR5e"])
@pytest.mark.parametrize("task", ["Lift", "Stack"])
def test_expert_solves_seeds(task, robot):
    env = RobosuiteEnvConfig(task=task, robot=robot, obs_type="state").make_single_env(render_mode=None)
    expert = make_expert("robosuite", task)
    try:
        seeds = [11, 12]
        results = [_rollout(env, expert, seed)[0] for seed in seeds]
        assert all(results), f"{task}/{robot}: successes per seed {dict(zip(seeds, results))}"
    finally:
        env.close()


def test_expert_rng_gives_different_demonstrations_of_the_same_scene():
    env = RobosuiteEnvConfig(task="Lift", robot="Panda", obs_type="state").make_single_env(render_mode=None)
    expert = make_expert("robosuite", "Lift")
    try:
        ok_a, a = _rollout(env, expert, seed=7, rng_seed=1)
        ok_b, b = _rollout(env, expert, seed=7, rng_seed=2)
        ok_c, c = _rollout(env, expert, seed=7, rng_seed=1)
        assert ok_a and ok_b
        np.testing.assert_array_equal(a, c)  # same env seed + same rng: identical demonstration
        n = min(len(a), len(b))
        assert len(a) != len(b) or np.abs(a[:n] - b[:n]).max() > 0.1
    finally:
        env.close()


def test_expert_errors():
    with pytest.raises(ValueError, match="no scripted expert"):
        make_expert("robosuite", "Door")
    env = RobosuiteEnvConfig(task="Lift", robot="Panda", obs_type="state", control_mode="OSC_POSITION")
    with pytest.raises(ValueError, match="OSC_POSE"):
        make_expert("robosuite", "Lift").reset(env.make_single_env(render_mode=None), np.random.default_rng(0))
