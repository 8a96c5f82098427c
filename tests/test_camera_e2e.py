"""Cameras end to end on ManiSkill: record video demonstrations with the expert, train a tiny camera-only
icrt_histat (no environment state) with lerobot-train, evaluate it with lerobot-eval from pixels."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from _integration_common import check_eval_info, run_logged

BIN = Path(sys.executable).parent
CAMERA = ["--env.type=maniskill", "--env.task=PickCube-v1", "--env.obs_type=pixels_agent_pos",
          "--env.camera_names=[base_camera]", "--env.observation_height=32", "--env.observation_width=32"]


def test_camera_only_policy_records_trains_and_evaluates(tmp_path):
    data = tmp_path / "data"
    run_logged([str(BIN / "lerobot-histat-record"), *CAMERA, "--num_episodes=2", f"--root={data}",
                "--repo_id=local/cam_e2e", "--seed=0", "--num_workers=1"], tmp_path / "record.log", 900)
    info = json.loads((data / "meta" / "info.json").read_text())
    assert info["features"]["observation.images.base_camera"]["dtype"] == "video"  # decoded by training below
    assert "observation.environment_state" in info["features"]  # recorded, and left out by the policy

    train_dir = tmp_path / "train"
    out = run_logged([str(BIN / "lerobot-train"), "--policy.type=icrt_histat", "--policy.tokenizer.type=mlp",
                "--policy.use_env_state=false", "--policy.vision_backbone=plain_conv", "--policy.d_model=32",
                "--policy.n_layers=1", "--policy.n_heads=2", "--policy.state_hidden_dim=32",
                "--policy.image_feature_dim=16", "--policy.action_proj_hidden_dim=32", "--policy.head_hidden_dim=32",
                "--policy.max_prompt_steps=8", "--policy.n_query_steps=4", "--policy.queries_per_prompt=1",
                "--policy.device=cpu", "--policy.push_to_hub=false", "--wandb.enable=false",
                "--dataset.repo_id=local/cam_e2e", f"--dataset.root={data}", "--steps=2", "--batch_size=2",
                "--save_freq=2", "--num_workers=0", f"--output_dir={train_dir}"], tmp_path / "train.log", 900)
    ckpt = train_dir / "checkpoints" / "last" / "pretrained_model"
    inputs = json.loads((ckpt / "config.json").read_text())["input_features"]
    assert sorted(inputs) == ["observation.images.base_camera", "observation.state"], out[-2000:]

    eval_dir = tmp_path / "eval"
    out = run_logged([str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", "--policy.device=cpu", *CAMERA,
                "--env.episode_length=10", "--eval.n_episodes=1", "--eval.batch_size=1", "--seed=300000",
                f"--output_dir={eval_dir}"], tmp_path / "eval.log", 900)
    result = json.loads((eval_dir / "eval_info.json").read_text())
    assert result["overall"]["n_episodes"] == 1, out[-2000:]
    assert check_eval_info(result, 1) == [False]  # 2 training steps and 10 env steps cannot lift the cube
