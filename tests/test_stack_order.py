"""The StackOrder family: the order is hidden from the observation, the split is sound, stages are scored from
the simulator's 'on' matrix, the expert solves every order."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from _family_checks import assert_variants_observe_alike
from lerobot_histat.envs.families.stack_order import HEIGHTS, STACK_ORDER, StackOrderFamily, stacked_order
from lerobot_histat.envs.families.stack_order import stages_completed
from lerobot_histat.envs.maniskill import TASKS, ManiSkillEnvConfig, environment_state_names
from lerobot_histat.experts.base import make_expert, registered_experts
from lerobot_histat.experts.evaluate import run_expert_episode

RED, GREEN, BLUE = range(3)


def test_family_has_six_orders_with_their_own_text():
    variants = STACK_ORDER.variants
    assert len(variants) == 6 and len({v.description for v in variants.values()}) == 6
    v = variants["StackOrder-red-blue-green-v1"]
    assert v.order == ("red", "blue", "green")
    assert v.description == "stack the blue cube on the red cube, then the green cube on the blue cube"
    assert TASKS[v.task].description == v.description and TASKS[v.task].default_episode_length == 200
    assert STACK_ORDER.by_description(f" {v.description} ") == v
    with pytest.raises(KeyError, match="not a StackOrder task"):
        STACK_ORDER.by_description("put the red cube in the yellow zone")
    assert all(("maniskill", t) in registered_experts() for t in variants)


def test_state_names_the_three_cubes_as_entities_and_hides_the_order():
    names = environment_state_names("StackOrder-green-red-blue-v1")
    assert len(names) == 30 == ManiSkillEnvConfig(task="StackOrder-green-red-blue-v1").env_state_dim
    for c in STACK_ORDER.cubes:
        assert f"{c}_cube_pose_qz" in names and f"tcp_to_{c}_cube_z" in names
    assert {TASKS[t].state_blocks for t in STACK_ORDER.variants} == {STACK_ORDER.state_blocks}
    # the oracle's state: a cube one-hot per height, bottom first
    cfg = ManiSkillEnvConfig(task="StackOrder-green-red-blue-v1", task_in_state=True)
    assert cfg.features["environment_state"].shape == (39,)
    hots = STACK_ORDER.one_hots(STACK_ORDER.variant("green", "red", "blue"))
    np.testing.assert_array_equal(hots.reshape(3, 3), np.eye(3)[[GREEN, RED, BLUE]])
    assert STACK_ORDER.one_hot_names[:3] == ["task_bottom_red", "task_bottom_green", "task_bottom_blue"]


def test_split_shows_every_cube_at_every_height_in_training():
    train, held = set(STACK_ORDER.train_orders), set(STACK_ORDER.held_out_orders)
    assert len(train) == 4 and len(held) == 2 and not train & held
    assert held == {("green", "red", "blue"), ("blue", "green", "red")}
    for h in range(len(HEIGHTS)):
        assert {o[h] for o in train} == set(STACK_ORDER.cubes)
    # a split whose training orders never put blue at the bottom is refused
    bad_train = (("red", "green", "blue"), ("green", "blue", "red"), ("red", "blue", "green"),
                 ("green", "red", "blue"))
    bad = dataclasses.replace(STACK_ORDER, train_orders=bad_train,
                              held_out_orders=tuple(o for o in STACK_ORDER.orders() if o not in bad_train))
    with pytest.raises(ValueError, match="every cube must appear at every height"):
        bad.check()
    with pytest.raises(ValueError, match="must split"):
        dataclasses.replace(STACK_ORDER, held_out_orders=STACK_ORDER.held_out_orders[:1]).check()
    assert isinstance(STACK_ORDER, StackOrderFamily)
    assert STACK_ORDER.seeds["train_demos"] == 0 and STACK_ORDER.seeds["prompt_demos"] == 500_000


def _on(*pairs) -> np.ndarray:
    on = np.zeros((3, 3), dtype=bool)
    for i, j in pairs:
        on[i, j] = True
    return on


def test_stages_are_scored_for_any_order_from_the_on_matrix():
    rgb, bgr = (RED, GREEN, BLUE), (BLUE, GREEN, RED)
    nothing, green_on_red = _on(), _on((GREEN, RED))
    tower = _on((GREEN, RED), (BLUE, GREEN))  # red at the bottom, green, blue on top
    assert [stages_completed(m, rgb) for m in (nothing, green_on_red, tower)] == [0, 1, 2]
    assert stages_completed(tower, bgr) == 0
    assert stages_completed(tower, (GREEN, BLUE, RED)) == 1  # blue on green is that order's first stage
    assert stages_completed(tower, (BLUE, RED, GREEN)) == 0
    # the top on the middle without the middle on the bottom: the order says which first, so nothing counts
    assert stages_completed(_on((BLUE, GREEN)), rgb) == 0
    assert stages_completed(_on((BLUE, GREEN)), (GREEN, BLUE, RED)) == 1
    assert stacked_order(tower) == rgb
    assert stacked_order(green_on_red) is None and stacked_order(nothing) is None
    v = STACK_ORDER.variant("red", "green", "blue")
    assert STACK_ORDER.stages_completed(tower, v) == 2
    with pytest.raises(ValueError, match="3 x 3"):
        stages_completed(np.zeros((2, 2), dtype=bool), rgb)
    with pytest.raises(ValueError, match="three different cubes"):
        stages_completed(tower, (RED, RED, BLUE))


@pytest.fixture(scope="module")
def family_envs():
    built = {}
    yield lambda task: built.setdefault(task, ManiSkillEnvConfig(task=task).make_single_env(render_mode=None))
    for env in built.values():
        env.close()


def test_two_orders_from_one_seed_give_identical_observations(family_envs):
    """The order is really hidden: only a prompt can tell the orders apart."""
    a, b = family_envs("StackOrder-red-green-blue-v1"), family_envs("StackOrder-blue-green-red-v1")
    assert_variants_observe_alike(a, b)
    # the cubes start apart and nothing stacked
    for seed in range(10):
        _, info = a.reset(seed=seed)
        xy = a.privileged_state()["cube_poses"][:, :2]
        gaps = np.linalg.norm(xy[:, None] - xy[None], axis=-1)[np.triu_indices(3, 1)]
        assert gaps.min() > 0.09, (seed, gaps.min())
        assert not info["on"].any() and info["stage"] == 0 and not info["is_success"]


# One order in the default suite (a held-out one, about 15 s of simulation); every order with -m slow.
@pytest.mark.parametrize("task", [pytest.param(t, marks=() if t == STACK_ORDER.held_out[0].task else pytest.mark.slow)
                                  for t in sorted(STACK_ORDER.variants)])
def test_expert_stacks_its_order_and_only_its_order(family_envs, task):
    env, expert = family_envs(task), make_expert("maniskill", task)
    v = STACK_ORDER.variants[task]
    seed = 900_100 + sorted(STACK_ORDER.variants).index(task)  # seeds the expert was not written on
    ok, steps = run_expert_episode(env, expert, seed=seed)
    assert ok and steps < env._max_episode_steps
    # judged by the simulator: the env's tower and nothing else
    on = env.privileged_state()["on"]
    bottom, middle, top = STACK_ORDER.order_indices(v)
    np.testing.assert_array_equal(on, _on((middle, bottom), (top, middle)))
    done = {(middle, bottom), (top, middle)}  # the (upper, lower) pairs standing
    for other in STACK_ORDER.variants.values():
        b, m, _ = STACK_ORDER.order_indices(other)
        want = 2 if other == v else int((m, b) in done)
        assert STACK_ORDER.stages_completed(on, other) == want, other.task


def _rename_env_state(ds, names: list[str]):
    """Give a synthetic dataset the env's real environment_state names (the entity rule reads them)."""
    import json

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    info_path = ds.root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["features"]["observation.environment_state"]["names"] = names
    info_path.write_text(json.dumps(info, indent=4))
    return LeRobotDataset(ds.repo_id, root=ds.root)


# In the default suite (issue 43 asks for it): 59 s of CPU (7 min of wall time beside a 2-worker recording
# at normal priority, the test at nice 10), about one CPU minute on an idle machine.
def test_lerobot_eval_with_a_held_out_orders_prompt(tmp_path):
    """The real lerobot-eval CLI on a held-out order, prompted by a user's dataset of that order, with a tiny
    untrained icrt_histat checkpoint on the general path (entity tokens found from StackOrder's names, the prompt
    memory and the family's entity pointer: a pick per step, two per kind)."""
    import json
    import subprocess

    import torch
    from _integration_common import VENV_BIN, check_eval_info, subprocess_env

    import lerobot_histat.tokenizers  # noqa: F401
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot_histat.datasets.synthetic import write_task_dataset
    from lerobot_histat.policies.icrt_histat import ICRTHistatConfig

    held = STACK_ORDER.held_out[0]
    names = environment_state_names(held.task)
    dims = dict(state_dim=16, env_state_dim=len(names), action_dim=7, camera=None)
    train = _rename_env_state(write_task_dataset(tmp_path / "train", "local/so_train",
                                                 [v.description for v in STACK_ORDER.train], episodes_per_task=1,
                                                 episode_len=10, seed=0, **dims), names)
    prompts = _rename_env_state(write_task_dataset(tmp_path / "prompts", "local/so_prompts", [held.description],
                                                   episodes_per_task=1, episode_len=10, seed=1, **dims), names)
    cfg = ICRTHistatConfig(device="cpu", n_query_steps=3, chunk_size=2, n_action_steps=1, max_prompt_steps=4,
                           d_model=16, n_layers=1, n_heads=2, state_hidden_dim=16, action_proj_hidden_dim=16,
                           head_hidden_dim=16, observation_tokens="entities", prompt_memory=True,
                           entity_pointer=True, entity_pointer_per_step=True, entity_pointer_heads=2)
    assert STACK_ORDER.entity_pointer_args == ["--policy.entity_pointer_per_step=true",
                                               "--policy.entity_pointer_heads=2"]
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=train.meta)
    assert [e[0] for e in policy.config.entity_layout["entities"]] == ["red", "green", "blue"]
    pre, post = make_pre_post_processors(cfg, dataset_stats=train.meta.stats)
    for part in (policy, pre, post):
        part.save_pretrained(tmp_path / "ckpt")
    out = tmp_path / "eval"
    cmd = [str(VENV_BIN / "lerobot-eval"), f"--policy.path={tmp_path / 'ckpt'}", "--policy.device=cpu",
           "--env.type=maniskill", f"--env.task={held.task}", "--env.obs_type=state", "--env.episode_length=5",
           "--eval.n_episodes=1", "--eval.batch_size=1", "--eval.use_async_envs=false",
           f"--policy.prompt_dataset_root={prompts.root}", "--policy.prompt_dataset_repo_id=local/so_prompts",
           f"--output_dir={out}"]
    run = subprocess.run(cmd, capture_output=True, text=True, env=subprocess_env(MUJOCO_GL="egl"), timeout=600)
    log = run.stdout + run.stderr
    assert run.returncode == 0, log[-6000:]
    assert check_eval_info(json.loads((out / "eval_info.json").read_text()), 1) == [False]  # untrained, 5 steps
    assert f"demonstrations of ['{held.description}'] from prompt dataset" in log, log[-3000:]
