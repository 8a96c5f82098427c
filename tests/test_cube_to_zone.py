"""The CubeToZone family: the task is hidden from the observation, the split is sound, the experts solve it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from _family_checks import assert_variants_observe_alike
from lerobot_histat.envs.families.cube_to_zone import CUBE_TO_ZONE, TaskFamily
from lerobot_histat.envs.maniskill import TASKS, ManiSkillEnvConfig
from lerobot_histat.experts.base import make_expert, registered_experts
from lerobot_histat.experts.evaluate import run_expert_episode


def test_family_has_nine_tasks_with_their_own_text():
    variants = CUBE_TO_ZONE.variants
    assert len(variants) == 9 and len({v.description for v in variants.values()}) == 9
    v = variants["CubeToZone-red-yellow-v1"]
    assert v.description == "put the red cube in the yellow zone"
    assert TASKS[v.task].description == v.description
    assert CUBE_TO_ZONE.by_description(" put the red cube in the yellow zone ") == v
    with pytest.raises(KeyError, match="not a CubeToZone task"):
        CUBE_TO_ZONE.by_description("pick up the red cube")
    assert all(("maniskill", t) in registered_experts() for t in variants)


def test_split_holds_out_three_pairs_and_trains_on_every_cube_and_zone():
    train, held = set(CUBE_TO_ZONE.train_pairs), set(CUBE_TO_ZONE.held_out_pairs)
    assert len(train) == 6 and len(held) == 3 and not train & held
    assert {c for c, _ in train} == set(CUBE_TO_ZONE.cubes) and {z for _, z in train} == set(CUBE_TO_ZONE.zones)
    # a split that never trains on the white zone is refused
    bad = dataclasses.replace(CUBE_TO_ZONE, train_pairs=(("red", "yellow"), ("green", "purple")),
                              held_out_pairs=tuple(p for p in CUBE_TO_ZONE.variants_pairs()
                                                   if p not in {("red", "yellow"), ("green", "purple")}))
    with pytest.raises(ValueError, match="every cube and every zone"):
        bad.check()
    with pytest.raises(ValueError, match="must split"):
        dataclasses.replace(CUBE_TO_ZONE, held_out_pairs=CUBE_TO_ZONE.held_out_pairs[:2]).check()
    assert isinstance(CUBE_TO_ZONE, TaskFamily)


def test_task_in_state_is_only_for_the_family():
    cfg = ManiSkillEnvConfig(task="CubeToZone-blue-white-v1", task_in_state=True)
    assert cfg.features["environment_state"].shape == (54,)
    with pytest.raises(ValueError, match="task_in_state"):
        ManiSkillEnvConfig(task="PickCube-v1", task_in_state=True)


@pytest.fixture(scope="module")
def family_envs():
    tasks = {v.task: v for v in CUBE_TO_ZONE.variants.values()}
    built = {t: ManiSkillEnvConfig(task=t).make_single_env(render_mode=None) for t in tasks}
    yield built
    for env in built.values():
        env.close()


def test_two_tasks_from_one_seed_give_identical_observations(family_envs):
    """The task is really hidden: only a prompt can tell the pairs apart."""
    a, b = family_envs["CubeToZone-red-yellow-v1"], family_envs["CubeToZone-blue-purple-v1"]
    assert_variants_observe_alike(a, b)


def test_layout_keeps_cubes_out_of_zones_and_apart(family_envs):
    env = family_envs["CubeToZone-green-white-v1"]
    for seed in range(20):
        obs, info = env.reset(seed=seed)
        s = env.privileged_state()
        xy = np.concatenate([s["cube_poses"][:, :2], s["zone_pos"][:, :2]])
        gaps = np.linalg.norm(xy[:, None] - xy[None], axis=-1)[np.triu_indices(6, 1)]
        assert gaps.min() > 0.09, (seed, gaps.min())
        assert not info["placed"].any() and not info["is_success"]


@pytest.mark.parametrize("task", sorted(CUBE_TO_ZONE.variants))
def test_expert_solves_its_pair_and_only_its_pair(family_envs, task):
    env, expert = family_envs[task], make_expert("maniskill", task)
    v = CUBE_TO_ZONE.variants[task]
    seed = 900_000 + sorted(CUBE_TO_ZONE.variants).index(task)  # seeds the expert was not written on
    ok, steps = run_expert_episode(env, expert, seed=seed)
    assert ok and steps < env._max_episode_steps
    # judged by the simulator: exactly the named cube rests in the named zone
    placed = env.placed()
    want = np.zeros((3, 3), dtype=bool)
    want[CUBE_TO_ZONE.cubes.index(v.cube), CUBE_TO_ZONE.zones.index(v.zone)] = True
    np.testing.assert_array_equal(placed, want)


def test_state_block_reads_each_block_where_the_feature_names_put_it():
    from lerobot_histat.envs.maniskill import environment_state_names, state_block
    from lerobot_histat.metrics.prompt_following import named_cube_to_zone_cm

    v = CUBE_TO_ZONE.train[0]
    names = environment_state_names(v.task)
    state = np.arange(len(names), dtype=np.float32)  # each value is its own index
    for block in (f"{v.cube}_cube_pose", f"{v.zone}_zone_pos", "tcp_to_blue_cube", "tcp_to_white_zone"):
        got = state_block(state, v.task, block)
        assert [names[int(i)] for i in got] == [n for n in names if n.startswith(block + "_")]
    with pytest.raises(KeyError, match="no block 'cube_pose'"):
        state_block(state, v.task, "cube_pose")
    state = np.zeros(len(names), dtype=np.float32)
    state[names.index(f"{v.cube}_cube_pose_x")], state[names.index(f"{v.zone}_zone_pos_y")] = 0.03, -0.04
    assert named_cube_to_zone_cm(state, v) == pytest.approx(5.0)
