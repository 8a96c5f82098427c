"""A policy comparison's runs (benchmarks/policy_compare.py): what one run and one calibration record,
the seconds-per-step arithmetic, and running them through ``lerobot-train``/``lerobot-eval`` (each stage
reused when a finished one with the same command is on disk)."""

from __future__ import annotations

import argparse
import json
import logging
import os
import shlex
import subprocess
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from lerobot_histat import compat
from lerobot_histat.metrics.stats import wilson
from lerobot_histat.suite.lerobot_cli import read_eval_info, run_logged  # offline env, log file, error with its tail

logger = logging.getLogger("policy_compare")


@dataclass
class Run:
    policy: str
    lr: float
    steps: int | str
    train_cmd: list[str]
    eval_cmd: list[str]
    select_cmd: list[str] | None = None
    train_s: float | None = None
    trained_utc: str | None = None
    train_sec_per_step: float | None = None  # updt_s + data_s of the run's own log (warm-up window skipped)
    train_compute_s: float | None = None  # train_sec_per_step * steps: what the wall-clock budget equalises
    load_at_train_start: float | None = None
    eval_s: float | None = None
    successes: int | None = None
    n_episodes: int | None = None
    seeds: list[int] = field(default_factory=list)
    wilson_95: tuple[float, float] | None = None
    select_s: float | None = None
    select_successes: int | None = None
    select_n_episodes: int | None = None
    select_seeds: list[int] = field(default_factory=list)
    select_wilson_95: tuple[float, float] | None = None
    error: str | None = None

    @property
    def name(self) -> str:
        return f"{self.policy}_lr{self.lr:g}"


@dataclass
class Calibration:
    policy: str
    cmd: list[str]
    calibration_steps: int
    log_freq: int
    windows: list[dict] = field(default_factory=list)  # {"step", "updt_s", "data_s"} per log window
    updt_s: float | None = None
    data_s: float | None = None
    sec_per_step: float | None = None
    wall_s: float | None = None
    load_before: list[float] = field(default_factory=list)
    load_after: list[float] = field(default_factory=list)
    steps: int | None = None  # round(train_minutes * 60 / sec_per_step)
    train_minutes: float | None = None


# --- arithmetic --------------------------------------------------------------------------------------
parse_train_log = compat.train_log_windows  # LeRobot's log text is read in one place (compat)


def sec_per_step(windows: list[dict]) -> tuple[float, float, float]:
    """(updt_s, data_s, their sum) averaged over the log windows after the first (start-up: workers
    spawning, first batches, lazy initialisation). Windows are equal-sized (one per ``log_freq`` steps)."""
    if len(windows) < 2:
        raise ValueError(f"the training log has {len(windows)} log window(s) with updt_s/data_s; two or more "
                         "are needed (the first is skipped as warm-up): raise --calibration_steps")
    later = windows[1:]
    updt = sum(w["updt_s"] for w in later) / len(later)
    data = sum(w["data_s"] for w in later) / len(later)
    return updt, data, updt + data


def budget_steps(train_minutes: float, seconds_per_step: float) -> int:
    """Training steps that fill ``train_minutes`` of training compute at ``seconds_per_step``."""
    if seconds_per_step <= 0:
        raise ValueError(f"seconds per step must be > 0, got {seconds_per_step}")
    return max(1, round(train_minutes * 60 / seconds_per_step))


# --- running -----------------------------------------------------------------------------------------
def _rm(path: Path) -> None:
    if path.exists():
        subprocess.run(["rm", "-rf", str(path)], check=True)


def utc_now() -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())


def _load_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text()) if path.is_file() else None
    except json.JSONDecodeError:
        return None


def cached_calibration(cal: Calibration, cal_dir: Path, args: argparse.Namespace) -> dict | None:
    """A finished calibration with the same command (its calibration.json), unless --fresh."""
    old = None if args.fresh else _load_json(cal_dir / "calibration.json")
    return old if old and old.get("cmd") == cal.cmd and old.get("sec_per_step") else None


def calibrate(cal: Calibration, cal_dir: Path, args: argparse.Namespace, reuse: bool = True) -> Calibration:
    """Time ``calibration_steps`` of one policy's training, or reuse a calibration with the same command."""
    old = cached_calibration(cal, cal_dir, args) if reuse else None
    if old:
        logger.info("%s: reusing %s (%.3f s/step)", cal_dir.name, cal_dir, old["sec_per_step"])
        old.pop("steps", None)
        old.pop("train_minutes", None)
        return Calibration(**{k: v for k, v in old.items() if k in Calibration.__dataclass_fields__})
    cal_dir.mkdir(parents=True, exist_ok=True)
    out = cal_dir / "train"
    _rm(out)
    logger.info("%s: %d steps\n  %s", cal_dir.name, cal.calibration_steps, shlex.join(cal.cmd))
    cal.load_before = list(os.getloadavg())
    cal.wall_s = run_logged(cal.cmd, cal_dir / "train.log", args.threads)
    cal.load_after = list(os.getloadavg())
    _rm(out)  # --save_checkpoint=false leaves only the config and logs; keep nothing but train.log
    cal.windows = parse_train_log((cal_dir / "train.log").read_text(errors="replace"))
    try:
        cal.updt_s, cal.data_s, cal.sec_per_step = sec_per_step(cal.windows)
    except ValueError as e:
        raise RuntimeError(f"{cal_dir.name} ({cal_dir / 'train.log'}): {e}") from None
    (cal_dir / "calibration.json").write_text(json.dumps(asdict(cal), indent=2))
    logger.info("%s: %.3f s/step (updt_s %.3f + data_s %.3f) over %d windows after warm-up; "
                "%.0f s wall", cal_dir.name, cal.sec_per_step, cal.updt_s, cal.data_s, len(cal.windows) - 1,
                cal.wall_s)
    return cal


def _evaluate(run: Run, which: str, cmd: list[str], run_dir: Path, args: argparse.Namespace,
              start_seed: int) -> None:
    out = run_dir / which
    _rm(out)
    logger.info("%s: evaluating (%s)\n  %s", run.name, which, shlex.join(cmd))
    wall = run_logged(cmd, run_dir / f"{which}.log", args.threads)
    info = read_eval_info(out)
    k, n = info.successes, info.episodes
    # lerobot-eval seeds episode i of the run with --seed + i (batches of envs take consecutive seeds).
    seeds, interval = [start_seed + i for i in range(n)], wilson(k, n)
    if which == "eval":
        run.eval_s, run.successes, run.n_episodes, run.seeds, run.wilson_95 = wall, k, n, seeds, interval
    else:
        run.select_s, run.select_successes, run.select_n_episodes = wall, k, n
        run.select_seeds, run.select_wilson_95 = seeds, interval
    logger.info("%s: %s %d/%d successes (%.0f s)", run.name, which, k, n, wall)


def execute(run: Run, run_dir: Path, args: argparse.Namespace) -> Run:
    """Train + evaluate one run; each stage is reused when a finished one with the same command exists."""
    record = run_dir / "run.json"
    old = None if args.fresh else _load_json(record)
    ckpt = run_dir / "train" / "checkpoints" / "last" / "pretrained_model"
    trained = bool(old and old.get("train_cmd") == run.train_cmd and old.get("trained_utc") and ckpt.is_dir())
    run_dir.mkdir(parents=True, exist_ok=True)
    if trained:
        logger.info("%s: reusing the training in %s", run.name, run_dir / "train")
        for key in ("train_s", "trained_utc", "train_sec_per_step", "train_compute_s", "load_at_train_start"):
            setattr(run, key, old.get(key))
    else:
        # lerobot-train refuses an existing output_dir without --resume; old evaluations are stale
        for sub in ("train", "eval", "select"):
            _rm(run_dir / sub)
        logger.info("%s: training %s steps\n  %s", run.name, run.steps, shlex.join(run.train_cmd))
        run.load_at_train_start = os.getloadavg()[0]
        run.train_s = run_logged(run.train_cmd, run_dir / "train.log", args.threads)
        run.trained_utc = utc_now()
        windows = parse_train_log((run_dir / "train.log").read_text(errors="replace"))
        if len(windows) >= 2:  # the run's own compute: checks that the budget came out equal
            run.train_sec_per_step = sec_per_step(windows)[2]
            run.train_compute_s = run.train_sec_per_step * int(run.steps)
        record.write_text(json.dumps(asdict(run), indent=2))  # a failed evaluation keeps the training
        logger.info("%s: trained in %.0f s", run.name, run.train_s)
    same_train = trained  # a new training invalidates both evaluations

    if same_train and old.get("eval_cmd") == run.eval_cmd and old.get("successes") is not None:
        for key in ("eval_s", "successes", "n_episodes", "seeds", "wilson_95"):
            setattr(run, key, old[key])
        run.wilson_95 = tuple(run.wilson_95)
    else:
        _evaluate(run, "eval", run.eval_cmd, run_dir, args, args.start_seed)
        record.write_text(json.dumps(asdict(run), indent=2))
    if run.select_cmd:
        if same_train and old.get("select_cmd") == run.select_cmd and old.get("select_successes") is not None:
            for key in ("select_s", "select_successes", "select_n_episodes", "select_seeds",
                        "select_wilson_95"):
                setattr(run, key, old[key])
            run.select_wilson_95 = tuple(run.select_wilson_95)
        else:
            _evaluate(run, "select", run.select_cmd, run_dir, args, args.select_start_seed)
    record.write_text(json.dumps(asdict(run), indent=2))
    return run
