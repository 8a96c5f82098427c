"""Running LeRobot's CLIs (and our recorder) as a user does, and reading what they write to disk.

Results come from files, never from log text: ``lerobot-eval``'s ``eval_info.json`` and the checkpoint
folders ``lerobot-train`` writes. :func:`read_eval_info` fails loudly when a LeRobot upgrade changes that
file's layout (``tests/test_suite.py`` runs it on a real ``lerobot-eval`` output).

Per-episode outcomes: ``eval_info.json`` (LeRobot 0.6.1) lists each task's per-episode successes and
returns in episode order, but neither seeds nor lengths. Seeds are LeRobot's own assignment (episode ``i``
of a task is reset with ``--seed`` + ``i``: ``eval_policy`` seeds batch ``b`` with ``start + b * batch_size``
onwards); lengths come from our envs, which append one line per seeded episode to the file named by
``LEROBOT_HISTAT_EPISODE_LOG`` (:data:`lerobot_histat.envs.base.EPISODE_LOG_ENV`). :func:`eval_episodes`
joins the two.
"""

from __future__ import annotations

import json
import logging
import os
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

logger = logging.getLogger(__name__)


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


def run_logged(cmd: list[str], log: Path, threads: int | None = None, extra_env: dict[str, str] | None = None) -> float:
    """Run ``cmd`` with its output in ``log``; its wall seconds, or a ``RuntimeError`` with the log's tail."""
    log.parent.mkdir(parents=True, exist_ok=True)
    env = {**offline_env(threads), **(extra_env or {})}
    t0 = time.perf_counter()
    with open(log, "w") as f:
        f.write(f"$ {shlex.join(cmd)}\n")
        f.flush()
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, check=False).returncode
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
    #: per episode, in lerobot-eval's order (tasks one after the other): success and return
    per_episode_success: tuple[bool, ...] = ()
    per_episode_sum_reward: tuple[float, ...] = ()
    #: episodes per task, in the same order
    per_task_episodes: tuple[int, ...] = ()


def read_eval_info(eval_dir: Path) -> EvalResult:
    """Success count, episode count, mean return, time and per-episode outcomes of one ``lerobot-eval``
    output folder."""
    path = Path(eval_dir) / "eval_info.json"
    if not path.is_file():
        raise FileNotFoundError(f"lerobot-eval wrote no {path}")
    info = json.loads(path.read_text())
    try:
        per_episode = [bool(s) for task in info["per_task"] for s in task["metrics"]["successes"]]
        rewards = [float(r) for task in info["per_task"] for r in task["metrics"]["sum_rewards"]]
        per_task = tuple(len(task["metrics"]["successes"]) for task in info["per_task"])
        overall = info["overall"]
        n, eval_s = int(overall["n_episodes"]), float(overall["eval_s"])
    except (KeyError, TypeError) as e:
        raise ValueError(f"{path}: not the eval_info.json layout of LeRobot 0.6 (missing {e}); the suite "
                         "reads per_task[].metrics.successes/sum_rewards and overall.n_episodes/eval_s") from None
    if len(per_episode) != n:
        raise ValueError(f"{path}: {len(per_episode)} per-episode successes but overall.n_episodes={n}")
    return EvalResult(sum(per_episode), n, sum(rewards) / max(len(rewards), 1), eval_s, tuple(per_episode),
                      tuple(rewards), per_task)


def read_episode_log(path: Path) -> dict[int, dict]:
    """Seed -> ``{"seed", "success", "length", "task"}`` from an env episode log (first line per seed);
    empty when the file is missing (an env type that does not write one)."""
    out: dict[int, dict] = {}
    path = Path(path)
    if path.is_file():
        for line in path.read_text().splitlines():
            if line.strip():
                ep = json.loads(line)
                out.setdefault(int(ep["seed"]), ep)
    return out


def eval_episodes(eval_dir: Path, start_seed: int, episode_log: Path | None = None, task: str | None = None,
                  info: EvalResult | None = None) -> list[dict]:
    """Each episode of one ``lerobot-eval`` folder: ``{"task", "seed", "success", "length", "sum_reward"}``.

    ``success``/``sum_reward`` are eval_info.json's (what the counts pool); ``seed`` is ``start_seed`` + the
    episode's index within its task, as lerobot-eval assigns them; ``length`` (env steps until the episode
    ended: success, failure or the step limit) is the env log's, None where it has no line for the seed or
    where the log's success disagrees with eval_info.json's (then the join is not trusted; a warning says so).
    ``info``: the folder's :func:`read_eval_info`, when the caller has read it already.
    """
    r = info or read_eval_info(eval_dir)
    log = read_episode_log(episode_log) if episode_log else {}
    episodes, i = [], 0
    for n_task in r.per_task_episodes:
        for j in range(n_task):
            seed = start_seed + j
            logged = log.get(seed)
            if logged is not None and bool(logged["success"]) != r.per_episode_success[i]:
                logger.warning("%s: episode %d (seed %d) succeeded %s in eval_info.json but %s in %s; its length "
                               "is not recorded", eval_dir, i, seed, r.per_episode_success[i], logged["success"],
                               episode_log)
                logged = None
            episodes.append({"task": task, "seed": seed, "success": r.per_episode_success[i],
                             "length": None if logged is None else int(logged["length"]),
                             "sum_reward": r.per_episode_sum_reward[i]})
            i += 1
    return episodes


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

