"""Scoring CubeToZone rollouts by the pair the simulator sees placed (``lerobot_histat.metrics.prompt_following``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lerobot_histat.envs.families.cube_to_zone import CUBE_TO_ZONE
from lerobot_histat.envs.maniskill import ManiSkillEnvConfig
from lerobot_histat.experts.base import make_expert
from lerobot_histat.metrics.prompt_following import (
    EpisodeOutcome,
    other_pair,
    replay_prompts,
    run_prompted_episodes,
    summarise,
)

TASK = "CubeToZone-green-yellow-v1"


def _expert_actions(task: str, seed: int) -> np.ndarray:
    env = ManiSkillEnvConfig(task=task).make_single_env(render_mode=None)
    expert = make_expert("maniskill", task)
    env.reset(seed=seed)
    expert.reset(env, np.random.default_rng(seed))
    actions = []
    try:
        for _ in range(env._max_episode_steps):
            actions.append(expert.act(env))
            *_, term, trunc, info = env.step(actions[-1])
            if term or trunc:
                break
        assert info["is_success"]
    finally:
        env.close()
    return np.stack(actions)


def test_replay_scores_the_pair_the_simulator_sees_placed():
    actions = _expert_actions(TASK, seed=11)
    cfg = ManiSkillEnvConfig(task=TASK)
    # The demonstration's own layout: replaying it places the green cube in the yellow zone, whatever the env
    # says its task is (judged by the simulator, not by the env's task).
    same = replay_prompts(cfg, "CubeToZone-red-white-v1", [11], [actions], prompt_task=TASK)[0]
    assert same.placed == TASK and same.followed_prompt and not same.did_env_task
    # Another layout: the same actions miss (this is the floor the table measures).
    other = replay_prompts(cfg, TASK, [12, 13], [actions], prompt_task=TASK)
    assert all(o.placed != TASK for o in other)


def test_summary_counts_and_intervals():
    outs = [EpisodeOutcome(0, TASK, TASK, TASK, 40), EpisodeOutcome(1, TASK, "CubeToZone-red-white-v1", TASK, 40),
            EpisodeOutcome(2, TASK, None, None, 100)]
    s = summarise(outs)
    assert s["n"] == 3 and s["did_env_task"]["k"] == 2 and s["followed_prompt"]["k"] == 1
    assert s["placed_nothing"]["k"] == 1
    lo, hi = s["did_env_task"]["ci95"]
    assert 0 < lo < 2 / 3 < hi < 1
    pool = list(CUBE_TO_ZONE.variants.values())
    v = CUBE_TO_ZONE.variants[TASK]
    assert {other_pair(v, pool, k) for k in range(8)} == set(pool) - {v}


class _ScriptedPolicy(torch.nn.Module):
    """Stands in for a trained policy: replays an expert's actions (checks the rollout loop's plumbing)."""

    def __init__(self, actions: np.ndarray):
        super().__init__()
        self.actions = torch.from_numpy(actions)
        self.config = type("Cfg", (), {"prompt_task": None, "use_prompt": True, "type": "icrt_histat"})()
        self.seen_prompt_tasks: list = []

    def reset(self):
        self.t = 0

    def select_action(self, batch):
        self.seen_prompt_tasks.append(self.config.prompt_task)
        a = self.actions[min(self.t, len(self.actions) - 1)]
        self.t += 1
        return a[None].expand(len(batch["task"]), -1).clone()


def test_rollout_loop_stops_at_the_first_placement_and_restores_the_prompt_option():
    actions = _expert_actions(TASK, seed=21)
    policy = _ScriptedPolicy(actions)
    identity = lambda x: x  # noqa: E731
    out = run_prompted_episodes(policy, identity, identity, ManiSkillEnvConfig(task=TASK), TASK, [21],
                                prompt_task="CubeToZone-blue-purple-v1", batch_size=1)
    assert out[0].placed == TASK and out[0].did_env_task and not out[0].followed_prompt
    assert out[0].steps <= len(actions)
    # the prompt's task text was what the policy was told to pick its prompt by, and is restored after
    assert set(policy.seen_prompt_tasks) == {"put the blue cube in the purple zone"}
    assert policy.config.prompt_task is None


@pytest.mark.parametrize("bad", ["PickCube-v1"])
def test_prompt_following_is_for_the_family(bad):
    with pytest.raises(KeyError):
        run_prompted_episodes(_ScriptedPolicy(np.zeros((1, 7), np.float32)), None, None,
                              ManiSkillEnvConfig(task=TASK), TASK, [0], prompt_task=bad)
