"""Success rate of a scripted expert over many seeds, for any of our env types.

    python -m lerobot_histat.experts.evaluate --env.type=maniskill --env.task=PickCube-v1 --num_seeds=100
    python -m lerobot_histat.experts.evaluate --env.type=robosuite --env.task=Lift --num_seeds=100

Seed ``i`` of the run resets the env with ``seed_offset + i`` and hands the expert
``np.random.default_rng(seed_offset + i)``, so a run is reproducible. An episode counts as a success
when the env reports ``info["is_success"]`` on any step before it ends. The result for the task is merged
into ``results/expert_success_<env type>.json`` (other tasks already in the file are kept): success
count and rate, a Wilson 95 % interval, mean episode length (all episodes and successful ones), the
failed seeds, wall time, the command and the machine.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import os
import platform
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from lerobot.envs.configs import EnvConfig
from tqdm import tqdm

import lerobot_histat.envs  # noqa: F401  (registers our env types before draccus parses --env.type)
from lerobot_histat.atomic_write import write_text_atomically
from lerobot_histat.compat import EVAL_STEP_LIMIT_ATTRIBUTE
from lerobot_histat.metrics.stats import wilson_interval

logger = logging.getLogger(__name__)


def run_expert_episode(env, expert, seed: int, rng: np.random.Generator | None = None,
                       max_steps: int | None = None) -> tuple[bool, int]:
    """Reset ``env`` with ``seed``, let ``expert`` act until the episode ends. Returns (success, steps)."""
    rng = np.random.default_rng(seed) if rng is None else rng
    env.reset(seed=seed)
    expert.reset(env, rng)
    limit = max_steps or getattr(env, EVAL_STEP_LIMIT_ATTRIBUTE, None) or 1000
    success, steps = False, 0
    for steps in range(1, limit + 1):
        _, _, terminated, truncated, info = env.step(expert.act(env))
        success = success or bool(info.get("is_success", False))
        if terminated or truncated:
            break
    return success, steps


def evaluate_expert(env_cfg, num_seeds: int = 100, seed_offset: int = 0) -> dict[str, Any]:
    """Run the registered expert of ``env_cfg``'s (type, task) over ``num_seeds`` seeds."""
    from lerobot_histat.experts.base import make_expert

    if num_seeds < 1:
        raise ValueError(f"num_seeds must be >= 1, got {num_seeds}")
    if not hasattr(env_cfg, "make_single_env"):
        raise TypeError(
            f"env type {env_cfg.type!r} has no make_single_env(); the expert evaluator works with our env "
            "types (maniskill, robosuite)"
        )
    expert = make_expert(env_cfg.type, env_cfg.task)
    env = env_cfg.make_single_env(render_mode=None)
    successes, lengths, failed = [], [], []
    start = time.perf_counter()
    try:
        bar = tqdm(range(seed_offset, seed_offset + num_seeds), desc=f"{env_cfg.type}:{env_cfg.task}")
        for seed in bar:
            ok, steps = run_expert_episode(env, expert, seed)
            successes.append(ok)
            lengths.append(steps)
            if not ok:
                failed.append(seed)
            bar.set_postfix(success=f"{np.mean(successes):.2f}")
    finally:
        env.close()
    wall = time.perf_counter() - start
    k, n = int(np.sum(successes)), len(successes)
    lo, hi = wilson_interval(k, n)
    ok_lengths = [length for length, ok in zip(lengths, successes, strict=True) if ok]
    return {
        "task": env_cfg.task,
        # robosuite runs one task on several robots: keep them apart in the JSON
        "robot": getattr(env_cfg, "robot", None),
        "num_seeds": n,
        "seeds": [seed_offset, seed_offset + n - 1],
        "successes": k,
        "success_rate": k / n,
        "wilson_95": [lo, hi],
        "mean_episode_length": float(np.mean(lengths)),
        "mean_episode_length_success": float(np.mean(ok_lengths)) if ok_lengths else None,
        "episode_length_limit": int(getattr(env_cfg, "episode_length", 0) or 0),
        "failed_seeds": failed,
        "wall_time_s": round(wall, 2),
        "obs_type": getattr(env_cfg, "obs_type", None),
        "control_mode": getattr(env_cfg, "control_mode", None),
    }


def result_key(result: dict[str, Any]) -> str:
    """``task``, or ``task/robot`` when the env type has a robot choice."""
    return f"{result['task']}/{result['robot']}" if result.get("robot") else str(result["task"])


def merge_result(path: Path, env_type: str, result: dict[str, Any], extra: dict[str, Any]) -> dict:
    """Add ``result`` under ``tasks[result_key(result)]`` of the JSON at ``path``, keeping the other entries.
    Atomic write; a file that is not ours is never overwritten."""
    data: dict[str, Any] = {"env_type": env_type, "tasks": {}}
    if path.exists():
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(
                f"{path} exists but is not valid JSON ({e}); move it away or pass --output=OTHER.json "
                "(not overwriting it)"
            ) from None
        if data.get("env_type") != env_type or not isinstance(data.get("tasks"), dict):
            raise ValueError(
                f"{path} holds results for env type {data.get('env_type')!r}, not {env_type!r}; "
                "pass --output=OTHER.json (not overwriting it)"
            )
    data["tasks"][result_key(result)] = {**result, **extra}
    write_text_atomically(path, json.dumps(data, indent=2) + "\n")
    return data


def _machine() -> str:
    try:
        import torch

        gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    except Exception:  # noqa: BLE001  (informational only)
        gpu = "unknown GPU"
    from lerobot_histat.bench.machine import cpu_model

    return f"{cpu_model()} ({platform.machine()}), {os.cpu_count()} CPU cores, {gpu}"


def print_table(data: dict) -> None:
    print(f"\n{'task':<22} {'success':>9} {'rate':>6} {'wilson 95%':>15} {'mean len':>9} {'time s':>7}")
    for task, r in sorted(data["tasks"].items()):
        lo, hi = r["wilson_95"]
        print(
            f"{task:<22} {r['successes']:>4}/{r['num_seeds']:<4} {r['success_rate']:>6.2f} "
            f"{f'[{lo:.2f}, {hi:.2f}]':>15} {r['mean_episode_length']:>9.1f} {r['wall_time_s']:>7.1f}"
        )


@dataclass
class EvaluateExpertConfig:
    """CLI of ``python -m lerobot_histat.experts.evaluate``."""

    env: EnvConfig
    num_seeds: int = 100
    seed_offset: int = 0
    #: default results/expert_success_<env type>.json
    output: str | None = None


def main(argv: list[str] | None = None) -> dict:
    import draccus

    logging.basicConfig(level=logging.INFO)
    argv = sys.argv[1:] if argv is None else argv
    cfg = draccus.parse(config_class=EvaluateExpertConfig, args=argv)
    result = evaluate_expert(cfg.env, num_seeds=cfg.num_seeds, seed_offset=cfg.seed_offset)
    out = Path(cfg.output or f"results/expert_success_{cfg.env.type}.json")
    extra = {
        "command": "python -m lerobot_histat.experts.evaluate " + shlex.join(argv),
        "machine": _machine(),
        "date_utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }
    data = merge_result(out, cfg.env.type, result, extra)
    print_table(data)
    print(f"wrote {out}")
    return data


if __name__ == "__main__":
    main()
