"""Shared helpers for the integration tests (plugin discovery, lerobot-train e2e, Hub card, torchrun).

Not a test module (leading underscore): imported by tests/test_lerobot_train_e2e.py,
tests/test_hub_card.py and tests/test_distributed_train.py.
"""

from __future__ import annotations

import contextlib
import logging
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

logger = logging.getLogger(__name__)

# The venv's console scripts sit next to the interpreter running pytest.
VENV_BIN = Path(sys.executable).parent
LEROBOT_TRAIN = VENV_BIN / "lerobot-train"
TORCHRUN = VENV_BIN / "torchrun"

ALL_TOKENIZERS = ("histat", "lipvq", "vq", "lfq", "fast", "bin", "mlp")

# Synthetic dataset used by every integration test: several tasks, several episodes each, state + a
# small camera. Episodes of 30 frames keep prompts short enough for a 2-core CPU.
DATASET_KW = dict(
    n_tasks=3, episodes_per_task=3, episode_len=30, state_dim=8, action_dim=7, camera=(32, 32), fps=10
)

# A tiny icrt_histat model (the defaults are sized for real training, not for a 3-step smoke run).
TINY_POLICY_ARGS: dict[str, str] = {
    "d_model": "32",
    "n_layers": "1",
    "n_heads": "2",
    "n_query_steps": "4",
    "chunk_size": "4",
    "max_prompt_steps": "12",
    "max_seq_len": "64",
    "image_feature_dim": "16",
    "state_hidden_dim": "32",
    "action_proj_hidden_dim": "32",
    "head_hidden_dim": "32",
}

# What every lerobot-train run in the tests gets.
TRAIN_ARGS: dict[str, str] = {
    "policy.type": "icrt_histat",
    "policy.device": "cpu",
    "policy.push_to_hub": "false",
    "wandb.enable": "false",
    "steps": "3",
    "batch_size": "2",
    "save_freq": "3",
    "env_eval_freq": "0",
    "log_freq": "1",
    "num_workers": "0",
    "seed": "1000",
}


def cli_args(dataset_root: Path, repo_id: str, output_dir: Path, tokenizer: str, **extra: str) -> list[str]:
    """``--key=value`` arguments of one lerobot-train run of icrt_histat with ``tokenizer``."""
    args = dict(TRAIN_ARGS)
    args.update({f"policy.{k}": v for k, v in TINY_POLICY_ARGS.items()})
    args.update(
        {
            "policy.tokenizer.type": tokenizer,
            "dataset.repo_id": repo_id,
            "dataset.root": str(dataset_root),
            "output_dir": str(output_dir),
            "job_name": f"it_{tokenizer}",
        }
    )
    args.update(extra)
    return [f"--{k}={v}" for k, v in args.items()]


def subprocess_env(**extra: str) -> dict[str, str]:
    """Environment for a LeRobot subprocess: offline, no wandb, CPU threads matching the machine."""
    env = dict(os.environ)
    env.update(
        HF_HUB_OFFLINE="1",
        HF_DATASETS_OFFLINE="1",
        WANDB_MODE="disabled",
        TOKENIZERS_PARALLELISM="false",
        PYTHONUNBUFFERED="1",
    )
    # One intra-op thread per process: these runs are tiny, and two OpenMP threads per process stall
    # badly when other processes share the machine's two cores (measured: ~10x slower per step).
    env.setdefault("OMP_NUM_THREADS", "1")
    env.update(extra)
    return env


@contextlib.contextmanager
def torch_threads(n: int):
    """Temporarily run this process's torch ops on ``n`` threads (restored afterwards)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def run_logged(cmd: list[str], log_path: Path, timeout: float, env: dict[str, str] | None = None) -> str:
    """Run ``cmd`` with stdout+stderr to ``log_path``; raise with the log's tail if it fails."""
    t0 = time.perf_counter()
    with open(log_path, "w") as f:
        proc = subprocess.run(
            cmd, stdout=f, stderr=subprocess.STDOUT, env=env or subprocess_env(), timeout=timeout
        )
    log = log_path.read_text()
    logger.info("%s: rc=%d in %.1f s", " ".join(map(str, cmd[:3])), proc.returncode, time.perf_counter() - t0)
    if proc.returncode != 0:
        raise AssertionError(
            f"command failed (rc={proc.returncode}): {' '.join(map(str, cmd))}\n--- log tail ---\n" + log[-6000:]
        )
    return log


def last_checkpoint(output_dir: Path) -> Path:
    """``<output_dir>/checkpoints/last/pretrained_model`` written by lerobot-train."""
    path = Path(output_dir) / "checkpoints" / "last" / "pretrained_model"
    assert path.is_dir(), f"no checkpoint at {path}; lerobot-train did not save one"
    return path


def train_in_process(args: list[str]) -> None:
    """LeRobot's own ``lerobot-train`` code path (plugin discovery, draccus parsing, ``train``) in this
    process: the same as the console script minus the interpreter start-up (~10 s on 2 busy cores)."""
    import draccus
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.scripts.lerobot_train import train
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    cfg = draccus.parse(config_class=TrainPipelineConfig, args=args)
    with torch_threads(1):  # as the subprocesses run (see subprocess_env)
        train(cfg)


def check_eval_info(info: dict, n_episodes: int) -> list[bool]:
    """Assert what a real ``lerobot-eval`` run must have written: ``n_episodes`` episodes, one success flag and
    a finite return per episode, and an overall success rate that is those flags' mean. Returns the flags."""
    import math

    successes = [bool(s) for task in info["per_task"] for s in task["metrics"]["successes"]]
    rewards = [float(r) for task in info["per_task"] for r in task["metrics"]["sum_rewards"]]
    assert info["overall"]["n_episodes"] == n_episodes == len(successes) == len(rewards), info["overall"]
    assert all(math.isfinite(r) for r in rewards), rewards
    assert info["overall"]["pc_success"] == pytest.approx(100.0 * sum(successes) / n_episodes)
    return successes
