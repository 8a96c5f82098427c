"""`lerobot-eval` runs our trained icrt_histat policy in both simulators (slow: run on purpose).

For each env type: record 3 expert episodes with the real `lerobot-histat-record` CLI, train
icrt_histat (HiST-AT) for a few steps with the real `lerobot-train`, then run the real `lerobot-eval
--policy.path=<checkpoint> --env.type=<type>` with no prompt options: the policy finds its prompt
demonstration in the training dataset by the task text the env reports. Checks that eval_info.json
holds a success rate over the requested episodes and that rollout videos were written.

    .venv/bin/python -m pytest -m slow tests/test_eval_icrt_sim.py
"""

from __future__ import annotations

import json

import pytest

from _integration_common import VENV_BIN, cli_args, last_checkpoint, run_logged, subprocess_env

ENVS = {
    "maniskill": ["--env.type=maniskill", "--env.task=PickCube-v1", "--env.obs_type=state"],
    "robosuite": ["--env.type=robosuite", "--env.task=Lift", "--env.robot=UR5e", "--env.obs_type=state"],
}


@pytest.mark.slow
@pytest.mark.parametrize("env_type", sorted(ENVS))
def test_lerobot_eval_runs_icrt_histat(tmp_path, env_type):
    env = subprocess_env(MUJOCO_GL="egl")
    data, repo = tmp_path / "data", f"local/eval_{env_type}"
    run_logged([str(VENV_BIN / "lerobot-histat-record"), *ENVS[env_type], "--num_episodes=3",
                f"--root={data}", f"--repo_id={repo}", "--seed=0"], tmp_path / "record.log", 900, env)

    out = tmp_path / "train"
    run_logged([str(VENV_BIN / "lerobot-train"),
                *cli_args(data, repo, out, "histat", **{"policy.max_prompt_steps": "16",
                                                       "policy.max_seq_len": "128"})],
               tmp_path / "train.log", 900, env)
    ckpt = last_checkpoint(out)

    eval_dir = tmp_path / "eval"
    run_logged([str(VENV_BIN / "lerobot-eval"), f"--policy.path={ckpt}", *ENVS[env_type],
                "--env.episode_length=25", "--eval.n_episodes=2", "--eval.batch_size=2",
                "--policy.device=cpu", f"--output_dir={eval_dir}", "--seed=100000"],
               tmp_path / "eval.log", 900, env)
    info = json.loads((eval_dir / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2
    assert 0.0 <= overall["pc_success"] <= 100.0
    videos = list(eval_dir.rglob("*.mp4"))
    assert videos and all(v.stat().st_size > 0 for v in videos), videos
