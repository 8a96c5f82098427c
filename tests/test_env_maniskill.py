"""The ManiSkill3 LeRobot env type: config validation, LeRobot's make_env, observation contract, and (slow)
expert demos -> ``lerobot-train`` ACT (2 steps) -> ``lerobot-eval --env.type=maniskill`` end to end."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_histat.envs.maniskill import AGENT_POS_DIM, TASKS, ManiSkillEnvConfig
from _integration_common import check_eval_info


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
    env_dim = (48 if task.startswith("CubeToZone-") else 30 if task.startswith("StackOrder-")
               else 14 if task == "StackCube-v1" else 10)
    assert state.features["environment_state"].shape == (env_dim,)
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


# -- LeRobot CLIs end to end (slow) -------------------------------------------------------------------------
BIN = Path(sys.executable).parent


def _record(root: Path, n_episodes: int = 2) -> None:
    """Expert episodes of PickCube written straight with LeRobotDataset.create (state observations)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_histat.experts.base import make_expert

    cfg = ManiSkillEnvConfig(task="PickCube-v1")
    env = cfg.make_single_env(render_mode=None)
    expert = make_expert("maniskill", cfg.task)
    features = {
        "observation.state": {"dtype": "float32", "shape": (16,), "names": env.agent_pos_names},
        "observation.environment_state": {
            "dtype": "float32", "shape": (cfg.env_state_dim,), "names": env.environment_state_names,
        },
        "action": {"dtype": "float32", "shape": (7,), "names": env.action_names},
    }
    ds = LeRobotDataset.create(repo_id="local/ms_pick", root=root, fps=cfg.fps, features=features,
                               use_videos=False)
    for seed in range(n_episodes):
        obs, _ = env.reset(seed=seed)
        expert.reset(env, np.random.default_rng(seed))
        for _ in range(cfg.episode_length):
            action = expert.act(env)
            ds.add_frame({"observation.state": obs["agent_pos"],
                          "observation.environment_state": obs["environment_state"],
                          "action": action, "task": env.task_description})
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
        ds.save_episode()
    ds.finalize()
    env.close()


def _run(cmd: list[str], cwd: Path) -> str:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=900)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{out[-4000:]}"
    return out


@pytest.mark.slow
def test_lerobot_eval_runs_act_checkpoint_on_maniskill(tmp_path):
    data = tmp_path / "data"
    _record(data)
    train_dir = tmp_path / "train"
    _run([str(BIN / "lerobot-train"), "--dataset.repo_id=local/ms_pick", f"--dataset.root={data}",
          "--policy.type=act", "--policy.device=cpu", "--policy.push_to_hub=false", "--wandb.enable=false",
          "--policy.chunk_size=10", "--policy.n_action_steps=10", "--policy.dim_model=64",
          "--policy.dim_feedforward=128", "--policy.n_encoder_layers=1", "--steps=2", "--batch_size=2",
          "--save_freq=2", "--num_workers=0", f"--output_dir={train_dir}"], cwd=tmp_path)
    ckpt = train_dir / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "config.json").exists()

    eval_dir = tmp_path / "eval"
    out = _run([str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", "--policy.device=cpu",
                "--env.type=maniskill", "--env.task=PickCube-v1", "--env.episode_length=30",
                "--eval.n_episodes=2", "--eval.batch_size=2", "--eval.use_async_envs=true",
                f"--output_dir={eval_dir}"], cwd=tmp_path)
    info = json.loads((eval_dir / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2, out[-2000:]
    # a 2-step ACT in 30 steps: flags consistent with the rate, and it cannot have lifted the cube
    assert check_eval_info(info, 2) == [False, False]
    videos = list(eval_dir.rglob("*.mp4"))
    assert videos, f"lerobot-eval wrote no video; files: {[str(p) for p in eval_dir.rglob('*')]}"
    shutil.rmtree(tmp_path, ignore_errors=True)
