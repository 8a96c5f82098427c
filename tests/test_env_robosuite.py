"""``--env.type=robosuite``: config validation, LeRobot's make_env, observation layout, seeding, depth.

The end-to-end check (record expert demos -> lerobot-train ACT 2 steps -> lerobot-eval 2 episodes)
is marked slow; run it with ``pytest -m slow tests/test_env_robosuite.py``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import draccus
import numpy as np
import pytest
from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env
from lerobot.envs.utils import env_to_policy_features, preprocess_observation

from lerobot_histat.envs.robosuite import RobosuiteEnvConfig
from _integration_common import check_eval_info


# -- config --------------------------------------------------------------------------------------
def test_registered_and_parsed_from_cli_flags():
    from dataclasses import dataclass

    @dataclass
    class Wrapper:
        env: EnvConfig

    cfg = draccus.parse(
        Wrapper,
        args=["--env.type=robosuite", "--env.task=Stack", "--env.robot=UR5e", "--env.obs_type=state"],
    ).env
    assert isinstance(cfg, RobosuiteEnvConfig)
    assert (cfg.task, cfg.robot, cfg.episode_length, cfg.type) == ("Stack", "UR5e", 300, "robosuite")


@pytest.mark.parametrize(
    ("robot", "task", "state_dim", "env_dim"),
    [("Panda", "Lift", 16, 10), ("UR5e", "Lift", 19, 10), ("Panda", "Stack", 16, 23), ("UR5e", "Stack", 19, 23)],
)
def test_features_and_policy_keys(robot, task, state_dim, env_dim):
    cfg = RobosuiteEnvConfig(task=task, robot=robot, camera_names=["agentview"], use_depth=True)
    pf = env_to_policy_features(cfg)
    assert pf["observation.state"].shape == (state_dim,)
    assert pf["observation.environment_state"].shape == (env_dim,)
    assert pf["action"].shape == (7,)
    # LeRobot converts visual features to channel-first
    assert pf["observation.images.agentview"].shape == (3, 64, 64)
    assert pf["observation.images.agentview_depth"].shape == (3, 64, 64)


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"task": "LiftTheMoon"}, "Lift, NutAssembly"),  # names the valid choices
        ({"robot": "Baxter"}, "Panda, UR5e"),
        ({"camera_names": ["agentview", "ceilingcam"]}, "robot0_eye_in_hand"),
        ({"control_mode": "TELEKINESIS"}, "OSC_POSE"),
        ({"robot": "UR5e", "control_mode": "IK_POSE"}, "OSC_POSITION"),
        ({"obs_type": "pixels_only"}, "pixels_agent_pos"),
        ({"task": "TwoArmLift"}, "Lift, NutAssembly"),  # two-arm tasks are not offered
    ],
)
def test_bad_config_raises_naming_the_choices(kwargs, needle):
    with pytest.raises(ValueError, match="valid choices") as exc:
        RobosuiteEnvConfig(**kwargs)
    assert needle in str(exc.value)


def test_other_registered_task_is_accepted_with_probed_dims():
    cfg = RobosuiteEnvConfig(task="NutAssemblySquare", robot="Panda", obs_type="state")
    env = cfg.make_single_env(render_mode=None)
    try:
        obs, _ = env.reset(seed=0)
        assert obs["environment_state"].shape == cfg.features["environment_state"].shape
        assert env.task_description == "fit the square nut onto the square peg"
    finally:
        env.close()
    # cameras of tasks outside the table-top pair are checked against the built model
    bad = RobosuiteEnvConfig(task="NutAssemblySquare", obs_type="state", camera_names=["nutcam"])
    with pytest.raises(ValueError, match="valid choices: .*agentview"):
        bad.make_single_env(render_mode=None).reset(seed=0)


def test_missing_simulator_fails_naming_the_install_fix():
    from lerobot_histat.envs.base import import_simulator

    with pytest.raises(ImportError, match="no-such-sim is a dependency of lerobot-histat.*constraints.txt"):
        import_simulator("no_such_simulator_module", "no-such-sim")


@pytest.mark.parametrize(("robot", "mode", "dim"), [("Panda", "OSC_POSITION", 4), ("UR5e", "JOINT_VELOCITY", 7)])
def test_other_control_modes(robot, mode, dim):
    cfg = RobosuiteEnvConfig(task="Lift", robot=robot, obs_type="state", control_mode=mode)
    assert cfg.features["action"].shape == (dim,)
    env = cfg.make_single_env(render_mode=None)
    try:
        env.reset(seed=0)
        assert env.action_space.shape == (dim,) and len(env.action_names) == dim
        env.step(np.zeros(dim, dtype=np.float32))
    finally:
        env.close()


# -- env through LeRobot's make_env ----------------------------------------------------------------
def _check_obs(obs: dict, cfg: RobosuiteEnvConfig, batch: int | None) -> None:
    lead = () if batch is None else (batch,)
    assert obs["agent_pos"].dtype == np.float32
    assert obs["agent_pos"].shape == lead + cfg.features["agent_pos"].shape
    assert obs["environment_state"].dtype == np.float32
    assert obs["environment_state"].shape == lead + cfg.features["environment_state"].shape
    if cfg.obs_type == "pixels_agent_pos":
        assert set(obs["pixels"]) == set(cfg.image_keys)
        for img in obs["pixels"].values():
            assert img.dtype == np.uint8
            assert img.shape == lead + (cfg.observation_height, cfg.observation_width, 3)
    else:
        assert "pixels" not in obs


@pytest.mark.parametrize("obs_type", ["state", "pixels_agent_pos"])
def test_make_env_steps_with_expected_observations(obs_type):
    cfg = RobosuiteEnvConfig(
        task="Lift", robot="UR5e", obs_type=obs_type, camera_names=["agentview"], episode_length=5, render_size=64
    )
    envs = make_env(cfg, n_envs=1)
    vec = envs["robosuite"][0]
    try:
        obs, info = vec.reset(seed=[0])
        _check_obs(obs, cfg, batch=1)
        assert vec.observation_space["agent_pos"].shape == (1, 19)
        assert list(vec.call("task_description")) == ["pick up the red cube and lift it"]
        assert list(vec.call("task")) == ["Lift"]
        assert vec.call("_max_episode_steps")[0] == 5
        assert vec.metadata["render_fps"] == 20
        frames = vec.call("render")
        assert frames[0].shape == (64, 64, 3) and frames[0].dtype == np.uint8
        truncated = np.array([False])
        for _ in range(5):
            obs, reward, terminated, truncated, info = vec.step(np.zeros((1, 7), dtype=np.float32))
            assert "is_success" in info and not info["is_success"][0]
        assert truncated[0], "episode_length=5 must truncate after 5 steps"
        batch = preprocess_observation(obs)
        assert batch["observation.state"].shape == (1, 19)
        assert batch["observation.environment_state"].shape == (1, 10)
        if obs_type == "pixels_agent_pos":
            assert batch["observation.images.agentview"].shape == (1, 3, 64, 64)
    finally:
        vec.close()


def test_reset_seed_determines_the_scene_and_actions_move_the_arm():
    cfg = RobosuiteEnvConfig(task="Stack", robot="Panda", obs_type="state")
    env = cfg.make_single_env(render_mode=None)
    try:
        a, _ = env.reset(seed=3)
        b, _ = env.reset(seed=3)
        c, _ = env.reset(seed=4)
        np.testing.assert_array_equal(a["environment_state"], b["environment_state"])
        assert not np.allclose(a["environment_state"], c["environment_state"])
        # global numpy RNG is left as it was (robosuite samples from it; we seed and restore)
        np.random.seed(123)
        expected = np.random.random()
        np.random.seed(123)
        env.reset(seed=5)
        assert np.random.random() == expected
        # OSC_POSE +x moves the end effector along world +x (base frame == world frame here)
        x0 = env.privileged_state()["eef_pos"][0]
        for _ in range(5):
            env.step(np.array([1, 0, 0, 0, 0, 0, -1], dtype=np.float32))
        assert env.privileged_state()["eef_pos"][0] - x0 > 0.02
        with pytest.raises(ValueError, match="expected"):
            env.step(np.zeros(6, dtype=np.float32))
    finally:
        env.close()


_RESET_STATE = r"""
import json
from lerobot_histat.envs.robosuite import RobosuiteEnvConfig
env = RobosuiteEnvConfig(task="Lift", robot="Panda", obs_type="state").make_single_env(render_mode=None)
obs, _ = env.reset(seed=5)
print(json.dumps(obs["environment_state"].tolist()))
"""


def test_reset_seed_gives_the_same_episode_in_another_process():
    """The scene model (Lift's cube size is random) is built under a fixed seed, so seed -> episode
    holds across processes, not only within one (recorded datasets and success rates rely on it)."""
    out = subprocess.run([sys.executable, "-c", _RESET_STATE], check=True, capture_output=True, text=True)
    other = np.array(json.loads(out.stdout.strip().splitlines()[-1]), dtype=np.float32)
    env = RobosuiteEnvConfig(task="Lift", robot="Panda", obs_type="state").make_single_env(render_mode=None)
    try:
        obs, _ = env.reset(seed=5)
        np.testing.assert_array_equal(obs["environment_state"], other)
    finally:
        env.close()


def test_depth_image_is_uint8_with_documented_scale():
    cfg = RobosuiteEnvConfig(task="Lift", robot="Panda", camera_names=["agentview"], use_depth=True)
    env = cfg.make_single_env(render_mode=None)
    try:
        obs, _ = env.reset(seed=0)
        rgb, depth = obs["pixels"]["agentview"], obs["pixels"]["agentview_depth"]
        assert depth.dtype == np.uint8 and depth.shape == (64, 64, 3)
        assert (depth[..., 0] == depth[..., 2]).all()  # one channel repeated
        # MuJoCo depth is distance along the optical axis (camera -z). Cast the ray of a pixel near the
        # bottom of the (upright) image, which sees the bare table top at z = 0.8 m: decoding that
        # pixel with value / 255 * depth_max_m must give the ray's axial distance to the table plane.
        sim = env.sim_env.sim
        cam = sim.model.camera_name2id("agentview")
        pos, rot = sim.data.cam_xpos[cam], sim.data.cam_xmat[cam].reshape(3, 3)
        f = 32 / np.tan(np.deg2rad(sim.model.cam_fovy[cam]) / 2)  # focal length in pixels (64x64)
        row, col = 58, 32
        ray = rot @ np.array([(col + 0.5 - 32) / f, -(row + 0.5 - 32) / f, -1.0])  # axial component 1
        expected = (0.8 - pos[2]) / ray[2]
        metres = depth[row, col, 0] / 255.0 * cfg.depth_max_m
        assert abs(metres - expected) < 0.02, (metres, expected)
        # upright images: the table (bright) fills the bottom rows, not the top ones
        assert rgb[-8:].mean() > rgb[:4].mean()
    finally:
        env.close()


def test_privileged_state_keys():
    env = RobosuiteEnvConfig(task="Stack", robot="UR5e", obs_type="state").make_single_env(render_mode=None)
    try:
        with pytest.raises(RuntimeError, match="reset"):
            env.privileged_state()
        env.reset(seed=0)
        s = env.privileged_state()
        for key in ("eef_pos", "eef_quat", "base_quat", "cubeA_pos", "cubeB_pos", "cubeA_half_size", "grasped"):
            assert key in s, key
        # world-frame cube positions: once settled (they are dropped from 1 cm), cube B rests on the table
        for _ in range(10):
            env.step(np.zeros(7, dtype=np.float32))
        s = env.privileged_state()
        assert abs(s["cubeB_pos"][2] - (s["table_height"][0] + s["cubeB_half_size"][2])) < 0.003
        assert abs(np.linalg.norm(s["finger_axis"]) - 1) < 1e-6
        assert len(env.environment_state_names) == 23
        assert len(env.agent_pos_names) == 19 and env.action_names[-1] == "gripper"
    finally:
        env.close()


# -- slow: the full LeRobot loop ---------------------------------------------------------------------
_RECORD = r"""
import sys, numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot_histat.envs.robosuite import RobosuiteEnvConfig
from lerobot_histat.experts import make_expert
root = sys.argv[1]
cfg = RobosuiteEnvConfig(task="Lift", robot="UR5e", obs_type="state")
env = cfg.make_single_env(render_mode=None)
obs, _ = env.reset(seed=0)
features = {
    "observation.state": {"dtype": "float32", "shape": obs["agent_pos"].shape, "names": env.agent_pos_names},
    "observation.environment_state": {"dtype": "float32", "shape": obs["environment_state"].shape,
                                      "names": env.environment_state_names},
    "action": {"dtype": "float32", "shape": (7,), "names": env.action_names},
}
ds = LeRobotDataset.create("local/robosuite_lift_tiny", fps=cfg.fps, features=features, root=root,
                           robot_type="UR5e", use_videos=False)
expert = make_expert("robosuite", "Lift")
for seed in range(2):
    obs, info = env.reset(seed=seed)
    expert.reset(env, np.random.default_rng(seed))
    for _ in range(cfg.episode_length):
        action = expert.act(env)
        ds.add_frame({"observation.state": obs["agent_pos"], "observation.environment_state": obs["environment_state"],
                      "action": action, "task": env.task_description})
        obs, _, term, trunc, info = env.step(action)
        if term or trunc:
            break
    assert info["is_success"]
    ds.save_episode()
ds.finalize()
"""


@pytest.mark.slow
def test_lerobot_train_and_eval_act_on_robosuite(tmp_path: Path):
    """Expert demos -> ``lerobot-train`` ACT (2 steps) -> ``lerobot-eval --env.type=robosuite`` (2 episodes)."""
    bindir = Path(sys.executable).parent
    data, train_out, eval_out = tmp_path / "data", tmp_path / "train", tmp_path / "eval"
    subprocess.run([sys.executable, "-c", _RECORD, str(data)], check=True)
    subprocess.run(
        [
            str(bindir / "lerobot-train"),
            "--policy.type=act",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            "--policy.chunk_size=10",
            "--policy.n_action_steps=10",
            "--policy.dim_model=64",
            "--policy.dim_feedforward=128",
            "--policy.n_encoder_layers=1",
            "--policy.n_decoder_layers=1",
            "--dataset.repo_id=local/robosuite_lift_tiny",
            f"--dataset.root={data}",
            "--batch_size=4",
            "--steps=2",
            "--save_freq=2",
            "--env_eval_freq=0",
            "--num_workers=0",
            "--wandb.enable=false",
            f"--output_dir={train_out}",
        ],
        check=True,
    )
    ckpt = train_out / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "config.json").exists()
    subprocess.run(
        [
            str(bindir / "lerobot-eval"),
            "--env.type=robosuite",
            "--env.task=Lift",
            "--env.robot=UR5e",
            "--env.obs_type=state",
            "--env.episode_length=20",
            "--env.render_size=64",
            f"--policy.path={ckpt}",
            "--policy.device=cpu",
            "--eval.n_episodes=2",
            "--eval.batch_size=1",
            f"--output_dir={eval_out}",
        ],
        check=True,
    )
    info = json.loads((eval_out / "eval_info.json").read_text())
    print("lerobot-eval overall:", json.dumps(info["overall"]))  # visible with pytest -s
    # flags consistent with the rate; a barely trained policy cannot lift the cube in 20 steps
    assert check_eval_info(info, 2) == [False, False]
    assert len(list((eval_out / "videos").rglob("*.mp4"))) >= 1
