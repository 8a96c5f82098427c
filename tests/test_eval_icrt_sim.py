"""`lerobot-eval` runs our trained icrt_histat policy in both simulators (slow: run on purpose).

For each env type: record 3 expert episodes with the real `lerobot-histat-record` CLI, train
icrt_histat (HiST-AT) for a few steps with the real `lerobot-train`, then run the real `lerobot-eval
--policy.path=<checkpoint> --env.type=<type>` with no prompt options and the training dataset deleted:
the checkpoint carries its prompt demonstrations and the policy picks one by the task text the env reports.
Checks that eval_info.json holds a success rate over the requested episodes and that rollout videos were
written; and that a PickCube checkpoint evaluated on robosuite Lift fails early, naming the mismatch.

    .venv/bin/python -m pytest -m slow tests/test_eval_icrt_sim.py
"""

from __future__ import annotations

import json
import shutil
import subprocess

import pytest

from _integration_common import VENV_BIN, check_eval_info, cli_args, last_checkpoint, run_logged, subprocess_env

ENVS = {
    "maniskill": ["--env.type=maniskill", "--env.task=PickCube-v1", "--env.obs_type=state"],
    "robosuite": ["--env.type=robosuite", "--env.task=Lift", "--env.robot=UR5e", "--env.obs_type=state"],
}


def _train(env_type: str, base) -> object:
    env = subprocess_env(MUJOCO_GL="egl")
    work = base / env_type
    data, repo = work / "data", f"local/eval_{env_type}"
    run_logged([str(VENV_BIN / "lerobot-histat-record"), *ENVS[env_type], "--num_episodes=3",
                f"--root={data}", f"--repo_id={repo}", "--seed=0"], work.parent / f"{env_type}_record.log", 900, env)
    out = work / "train"
    run_logged([str(VENV_BIN / "lerobot-train"),
                *cli_args(data, repo, out, "histat", **{"policy.max_prompt_steps": "16",
                                                       "policy.max_seq_len": "128"})],
               work.parent / f"{env_type}_train.log", 900, env)
    # The checkpoint carries its prompt demonstrations: evaluation must not need the training data.
    shutil.rmtree(data)
    return last_checkpoint(out)


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    base, cache = tmp_path_factory.mktemp("eval_sim"), {}

    def get(env_type):
        if env_type not in cache:
            cache[env_type] = _train(env_type, base)
        return cache[env_type]

    return get


@pytest.mark.slow
@pytest.mark.parametrize("env_type", sorted(ENVS))
def test_lerobot_eval_runs_icrt_histat(tmp_path, env_type, checkpoints):
    env = subprocess_env(MUJOCO_GL="egl")
    ckpt = checkpoints(env_type)
    eval_dir = tmp_path / "eval"
    run_logged([str(VENV_BIN / "lerobot-eval"), f"--policy.path={ckpt}", *ENVS[env_type],
                "--env.episode_length=25", "--eval.n_episodes=2", "--eval.batch_size=2",
                "--policy.device=cpu", f"--output_dir={eval_dir}", "--seed=100000"],
               tmp_path / "eval.log", 900, env)
    info = json.loads((eval_dir / "eval_info.json").read_text())
    overall = info["overall"]
    # flags consistent with the rate; a checkpoint of a few steps cannot solve the task in 25 steps
    assert check_eval_info(info, 2) == [False, False], overall
    videos = list(eval_dir.rglob("*.mp4"))
    assert videos and all(v.stat().st_size > 0 for v in videos), videos


@pytest.mark.slow
def test_pickcube_checkpoint_on_robosuite_lift_names_the_mismatch(tmp_path, checkpoints):
    """The new user's mistake of the architecture issue: a PickCube checkpoint evaluated on robosuite Lift.
    The pre-processor stops before normalisation and names the feature, both shapes and the fix."""
    ckpt = checkpoints("maniskill")
    proc = subprocess.run([str(VENV_BIN / "lerobot-eval"), f"--policy.path={ckpt}", *ENVS["robosuite"],
                           "--policy.prompt_task=pick up the red cube and move it to the green goal position",
                           "--env.episode_length=5", "--eval.n_episodes=1", "--eval.batch_size=1",
                           "--policy.device=cpu", f"--output_dir={tmp_path / 'eval'}"],
                          capture_output=True, text=True, env=subprocess_env(MUJOCO_GL="egl"), timeout=900)
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0
    assert "must match the size of tensor" not in out, out[-3000:]  # not the old error from deep inside
    assert "observation.state" in out and "(19,)" in out and "(16,)" in out, out[-3000:]
    assert "trained on" in out, out[-3000:]
