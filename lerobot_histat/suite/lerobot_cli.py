"""Running LeRobot's CLIs (and our recorder) as a user does, and reading what they write to disk.

Results come from files, never from log text: ``lerobot-eval``'s ``eval_info.json`` and the checkpoint
folders ``lerobot-train`` writes. :func:`read_eval_info` fails loudly when a LeRobot upgrade changes that
file's layout (``tests/test_suite.py`` runs it on a real ``lerobot-eval`` output).
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path


def cli(name: str) -> str:
    """Path of a console script installed beside this interpreter (``lerobot-train``, ...)."""
    path = Path(sys.executable).parent / name
    if not path.is_file():
        raise FileNotFoundError(f"{name} is not installed beside {sys.executable}; install the package into "
                                "this environment (`make setup`, or `pip install -e .` in the venv)")
    return str(path)


def offline_env(threads: int | None = None) -> dict[str, str]:
    """The environment every suite command runs in: offline Hub, no wandb, EGL rendering."""
    env = dict(os.environ)
    env.update(HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", WANDB_MODE="disabled", TOKENIZERS_PARALLELISM="false")
    if threads:
        env["OMP_NUM_THREADS"] = env["MKL_NUM_THREADS"] = str(threads)
    env.setdefault("MUJOCO_GL", "egl")
    env.setdefault("PYOPENGL_PLATFORM", "egl")
    return env


def run_logged(cmd: list[str], log: Path, threads: int | None = None) -> float:
    """Run ``cmd`` with its output in ``log``; its wall seconds, or a ``RuntimeError`` with the log's tail."""
    log.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(log, "w") as f:
        f.write(f"$ {shlex.join(cmd)}\n")
        f.flush()
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=offline_env(threads), check=False).returncode
    wall = time.perf_counter() - t0
    if rc != 0:
        tail = log.read_text(errors="replace")[-3000:]
        raise RuntimeError(f"command failed (rc={rc}, log {log}):\n{shlex.join(cmd)}\n--- log tail ---\n{tail}")
    return wall


@dataclass(frozen=True)
class EvalResult:
    successes: int
    episodes: int
    mean_sum_reward: float
    eval_seconds: float


def read_eval_info(eval_dir: Path) -> EvalResult:
    """Success count, episode count, mean return and time of one ``lerobot-eval`` output folder."""
    path = Path(eval_dir) / "eval_info.json"
    if not path.is_file():
        raise FileNotFoundError(f"lerobot-eval wrote no {path}")
    info = json.loads(path.read_text())
    try:
        per_episode = [bool(s) for task in info["per_task"] for s in task["metrics"]["successes"]]
        rewards = [float(r) for task in info["per_task"] for r in task["metrics"]["sum_rewards"]]
        overall = info["overall"]
        n, eval_s = int(overall["n_episodes"]), float(overall["eval_s"])
    except (KeyError, TypeError) as e:
        raise ValueError(f"{path}: not the eval_info.json layout of LeRobot 0.6 (missing {e}); the suite "
                         "reads per_task[].metrics.successes/sum_rewards and overall.n_episodes/eval_s") from None
    if len(per_episode) != n:
        raise ValueError(f"{path}: {len(per_episode)} per-episode successes but overall.n_episodes={n}")
    return EvalResult(sum(per_episode), n, sum(rewards) / max(len(rewards), 1), eval_s)


def last_checkpoint(train_dir: Path) -> Path | None:
    """``<train_dir>/checkpoints/last/pretrained_model`` when lerobot-train finished writing it."""
    model = Path(train_dir) / "checkpoints" / "last" / "pretrained_model"
    return model if (model / "model.safetensors").is_file() and (model / "config.json").is_file() else None


def step_checkpoints(train_dir: Path) -> list[tuple[int, Path]]:
    """``(step, pretrained_model folder)`` of every step checkpoint lerobot-train wrote (``checkpoints/<step>``,
    LeRobot's zero-padded step folders), in step order; ``last`` is a link to one of them and not listed."""
    root = Path(train_dir) / "checkpoints"
    found = [(int(d.name), d / "pretrained_model") for d in root.iterdir() if d.name.isdigit()] if root.is_dir() else []
    return sorted(c for c in found if (c[1] / "model.safetensors").is_file())

