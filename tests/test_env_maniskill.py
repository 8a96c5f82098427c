"""The ManiSkill3 LeRobot env type: config validation, LeRobot's make_env, observation contract."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from lerobot_histat.envs.maniskill import AGENT_POS_DIM, TASKS, ManiSkillEnvConfig

pytest.importorskip("mani_skill")


# -- config (no simulator) -------------------------------------------------------------------------------
def test_unknown_task_names_valid_choices():
    with pytest.raises(ValueError, match="PickCube-v1.*PushCube-v1.*StackCube-v1"):
        ManiSkillEnvConfig(task="OpenDrawer-v9")


def test_unknown_camera_names_valid_choices():
    with pytest.raises(ValueError, match="unknown camera 'wrist'.*base_camera.*hand_camera"):
        ManiSkillEnvConfig(obs_type="pixels_agent_pos", camera_names=["wrist"])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"obs_type": "pixels"}, "obs_type"),
        ({"control_mode": "pd_magic"}, "control_mode"),
        ({"sim_backend": "tpu"}, "sim_backend"),
        ({"fps": 30}, "fps must divide"),
        ({"obs_type": "pixels_agent_pos", "camera_names": []}, "at least one camera"),
    ],
)
def test_bad_config_values_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ManiSkillEnvConfig(**kwargs)


@pytest.mark.parametrize("task", sorted(TASKS))
def test_features_follow_task_and_obs_type(task):
    state = ManiSkillEnvConfig(task=task)
    assert state.features["action"].shape == (7,)
    assert state.features["agent_pos"].shape == (AGENT_POS_DIM,)
    assert state.features["environment_state"].shape == (14 if task == "StackCube-v1" else 10,)
    assert not any(k.startswith("pixels/") for k in state.features)
    assert state.episode_length == TASKS[task].default_episode_length

    pix = ManiSkillEnvConfig(
        task=task, obs_type="pixels_agent_pos", camera_names="base_camera,hand_camera", use_depth=True,
        observation_height=48, observation_width=40, control_mode="pd_ee_delta_pos",
    )
    assert pix.features["action"].shape == (4,)
    assert pix.robot_uids == "panda_wristcam"
    for key in ("base_camera", "hand_camera", "base_camera_depth", "hand_camera_depth"):
        assert pix.features[f"pixels/{key}"].shape == (48, 40, 3)
        assert pix.features_map[f"pixels/{key}"] == f"observation.images.{key}"


# -- simulator ------------------------------------------------------------------------------------------
def _check_obs(obs: dict, cfg: ManiSkillEnvConfig, batch: tuple[int, ...] = ()) -> None:
    assert obs["agent_pos"].shape == (*batch, AGENT_POS_DIM) and obs["agent_pos"].dtype == np.float32
    assert obs["environment_state"].shape == (*batch, cfg.env_state_dim)
    assert obs["environment_state"].dtype == np.float32
    assert np.all(np.isfinite(obs["agent_pos"])) and np.all(np.isfinite(obs["environment_state"]))
    if cfg.image_keys:
        assert sorted(obs["pixels"]) == sorted(cfg.image_keys)
        for img in obs["pixels"].values():
            assert img.shape == (*batch, cfg.observation_height, cfg.observation_width, 3)
            assert img.dtype == np.uint8
    else:
        assert "pixels" not in obs


def test_make_env_state_steps_and_feeds_lerobot_preprocessing():
    from lerobot.envs.factory import make_env
    from lerobot.envs.utils import env_to_policy_features, preprocess_observation

    cfg = ManiSkillEnvConfig(task="PickCube-v1", episode_length=3)
    envs = make_env(cfg, n_envs=2)
    assert list(envs) == ["maniskill"] and list(envs["maniskill"]) == [0]
    vec = envs["maniskill"][0]
    try:
        obs, info = vec.reset(seed=[0, 1])
        _check_obs(obs, cfg, batch=(2,))
        # different seeds, different cube positions
        assert not np.allclose(obs["environment_state"][0], obs["environment_state"][1])
        assert list(vec.call("task_description")) == [TASKS["PickCube-v1"].description] * 2
        assert list(vec.call("task")) == ["PickCube-v1"] * 2
        assert vec.call("_max_episode_steps")[0] == 3
        assert vec.metadata["render_fps"] == 20

        for step in range(3):
            obs, reward, terminated, truncated, info = vec.step(np.zeros((2, 7), np.float32))
            _check_obs(obs, cfg, batch=(2,))
            assert info["is_success"].dtype == bool and info["is_success"].shape == (2,)
        assert truncated.all() and not terminated.any()

        # What lerobot-eval hands the policy matches what the config declares.
        batch = preprocess_observation(obs)
        expected = env_to_policy_features(cfg)
        for key in ("observation.state", "observation.environment_state"):
            assert tuple(batch[key].shape[1:]) == expected[key].shape
            assert batch[key].dtype == torch.float32
    finally:
        vec.close()


def test_pixels_two_cameras_depth_render_and_privileged_state():
    cfg = ManiSkillEnvConfig(
        task="StackCube-v1", obs_type="pixels_agent_pos", camera_names=["base_camera", "hand_camera"],
        use_depth=True, observation_height=32, observation_width=48, render_size=64,
    )
    env = cfg.make_single_env()
    try:
        obs, info = env.reset(seed=0)
        _check_obs(obs, cfg)
        assert env.observation_space.contains(obs)
        assert info == {"is_success": False}
        # depth is 3 identical channels, not constant (table and cubes at different distances)
        depth = obs["pixels"]["base_camera_depth"]
        assert np.array_equal(depth[..., 0], depth[..., 2]) and depth.std() > 1
        assert obs["pixels"]["base_camera"].std() > 1  # a real image, not a blank
        obs, _, _, _, info = env.step(env.action_space.sample())
        _check_obs(obs, cfg)
        frame = env.render()
        assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8

        s = env.privileged_state()
        for key in ("tcp_pos", "tcp_quat", "qpos", "gripper_opening", "cube_pos", "cube_quat",
                    "target_cube_pos", "target_cube_quat"):
            assert key in s, key
        assert s["qpos"].shape == (9,) and s["tcp_quat"].shape == (4,)
        # agent_pos = qpos, tcp position, tcp quaternion; environment_state = both cube poses
        np.testing.assert_allclose(obs["agent_pos"][9:12], s["tcp_pos"], atol=1e-6)
        np.testing.assert_allclose(obs["environment_state"][7:10], s["target_cube_pos"], atol=1e-6)
    finally:
        env.close()


def test_cheap_import_and_missing_vulkan_device_says_what_to_install(tmp_path):
    """In a fresh interpreter: importing the module (what plugin registration does) must not import the
    simulator; and with no usable Vulkan driver, building an env raises an error naming what to install."""
    code = (
        "import sys\n"
        "from lerobot_histat.envs.maniskill import ManiSkillEnvConfig\n"
        "bad = [k for k in ('mani_skill', 'sapien') if k in sys.modules]\n"
        "assert not bad, f'simulator imported at module import: {bad}'\n"
        "ManiSkillEnvConfig().make_single_env(render_mode=None)\n"
    )
    env = {**os.environ, "VK_ICD_FILENAMES": str(tmp_path / "no_such_icd.json")}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=180)
    assert proc.returncode != 0
    assert "simulator imported" not in proc.stderr, proc.stderr[-2000:]
    assert "mesa-vulkan-drivers" in proc.stderr and "setup_system.sh" in proc.stderr, proc.stderr[-2000:]
