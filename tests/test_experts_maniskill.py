"""Scripted ManiSkill experts solve their tasks; the generic expert evaluator's statistics and JSON."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from lerobot_histat.envs.maniskill import ManiSkillEnvConfig
from lerobot_histat.experts.base import make_expert
from lerobot_histat.experts.evaluate import (
    evaluate_expert,
    merge_result,
    result_key,
    run_expert_episode,
)
from lerobot_histat.metrics.stats import wilson_interval

TASKS = ("PickCube-v1", "PushCube-v1", "StackCube-v1")


@pytest.fixture(scope="module")
def envs():
    built = {t: ManiSkillEnvConfig(task=t).make_single_env(render_mode=None) for t in TASKS}
    yield built
    for env in built.values():
        env.close()


@pytest.mark.parametrize("task", TASKS)
def test_expert_solves_three_seeds(envs, task):
    env, expert = envs[task], make_expert("maniskill", task)
    results = [run_expert_episode(env, expert, seed=1000 + i) for i in range(3)]
    assert all(ok for ok, _ in results), f"{task}: {results}"
    # success ends the episode (terminate_on_success) well before the step limit
    assert all(steps < env._max_episode_steps for _, steps in results)


def _actions(env, expert, seed: int, rng_seed: int, n: int = 12) -> np.ndarray:
    env.reset(seed=seed)
    expert.reset(env, np.random.default_rng(rng_seed))
    out = []
    for _ in range(n):
        a = expert.act(env)
        assert a.dtype == np.float32 and a.shape == env.action_space.shape
        assert env.action_space.contains(a)
        out.append(a)
        env.step(a)
    return np.stack(out)


def test_expert_is_reproducible_and_rng_gives_variety(envs):
    env, expert = envs["PickCube-v1"], make_expert("maniskill", "PickCube-v1")
    a = _actions(env, expert, seed=5, rng_seed=0)
    b = _actions(env, expert, seed=5, rng_seed=0)
    c = _actions(env, expert, seed=5, rng_seed=1)
    np.testing.assert_allclose(a, b, atol=1e-5)
    assert np.abs(a - c).max() > 0.05  # same initial state, a different demonstration


def test_expert_rejects_joint_control():
    cfg = ManiSkillEnvConfig(task="PickCube-v1", control_mode="pd_joint_pos")

    class FakeEnv:  # the expert checks the control mode before touching the simulator
        action_space = None

    fake = FakeEnv()
    fake.cfg = cfg
    with pytest.raises(ValueError, match="control_mode 'pd_joint_pos'.*pd_ee_delta_pose"):
        make_expert("maniskill", "PickCube-v1").reset(fake, np.random.default_rng(0))


def test_unknown_expert_names_known_ones():
    with pytest.raises(ValueError, match="maniskill:PickCube-v1"):
        make_expert("maniskill", "OpenDrawer-v9")


# -- evaluator ------------------------------------------------------------------------------------------
def _wilson_by_hand(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return centre - half, centre + half


@pytest.mark.parametrize(("k", "n"), [(95, 100), (100, 100), (0, 10), (7, 9)])
def test_wilson_interval_matches_formula(k, n):
    np.testing.assert_allclose(wilson_interval(k, n), _wilson_by_hand(k, n), atol=1e-9)


def test_wilson_interval_rejects_empty():
    with pytest.raises(ValueError, match="at least one trial"):
        wilson_interval(0, 0)


def test_evaluate_expert_and_merge_keep_other_tasks(tmp_path):
    cfg = ManiSkillEnvConfig(task="PushCube-v1")
    result = evaluate_expert(cfg, num_seeds=2, seed_offset=7)
    assert result["num_seeds"] == 2 and result["seeds"] == [7, 8]
    assert result["robot"] is None and result_key(result) == "PushCube-v1"
    assert result["successes"] == 2 and result["success_rate"] == 1.0
    assert 0 < result["mean_episode_length"] < cfg.episode_length
    lo, hi = result["wilson_95"]
    assert 0 < lo < 1 and hi == pytest.approx(1.0)

    out = tmp_path / "expert_success_maniskill.json"
    out.write_text(json.dumps({"env_type": "maniskill", "tasks": {"PickCube-v1": {"success_rate": 0.5}}}))
    data = merge_result(out, "maniskill", result, {"command": "test"})
    assert set(data["tasks"]) == {"PickCube-v1", "PushCube-v1"}
    assert json.loads(out.read_text()) == data


def test_merge_result_never_overwrites_foreign_or_broken_files(tmp_path):
    result = {"task": "PickCube-v1", "success_rate": 1.0}
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        merge_result(broken, "maniskill", result, {})
    assert broken.read_text() == "{not json"

    foreign = tmp_path / "foreign.json"
    foreign.write_text(json.dumps({"env_type": "robosuite", "tasks": {}}))
    with pytest.raises(ValueError, match="robosuite"):
        merge_result(foreign, "maniskill", result, {})


def test_result_key_keeps_robots_apart(tmp_path):
    out = tmp_path / "expert_success_robosuite.json"
    for robot in ("Panda", "UR5e"):
        merge_result(out, "robosuite", {"task": "Lift", "robot": robot, "success_rate": 1.0}, {})
    assert set(json.loads(out.read_text())["tasks"]) == {"Lift/Panda", "Lift/UR5e"}
