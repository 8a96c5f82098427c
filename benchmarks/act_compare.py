"""ACT vs ACT + HiST-AT on the same recorded demonstrations, through LeRobot's real CLIs.

For each policy -- LeRobot's own ACT (``--policy.type=act``, its cVAE encoder and KL term) and
``act_histat`` (the same ACT with the cVAE encoder replaced by an action tokenizer, HiST-AT by default)
-- and each learning rate of ``--lrs`` (the same values for both), this script

1. runs ``lerobot-train`` on the dataset given by ``--root``/``--repo_id`` with the same steps, batch,
   chunking, seed and shared options (``--common_args``) for both policies;
2. runs ``lerobot-eval`` on the last checkpoint: ``--eval_episodes`` episodes (default 50) on the
   seeds ``start_seed, start_seed + 1, ...`` (default 100000), identical for every run;
3. records the success count, the 95% Wilson interval, the exact commands and the wall-clock of
   training and evaluation.

It writes ``results/act_compare.json`` and a markdown table ``results/act_compare.md`` (``--results``),
with the machine (``_machine.py``), load average and git revision. Finished runs are kept in
``--work_dir`` and reused when the script is rerun with the same commands (``--fresh`` retrains).

With several learning rates the table shows every run and marks each policy's best; note that picking
the best on the evaluation seeds is optimistic for both policies alike (no held-out seed set).

Both policies keep LeRobot ACT's architecture defaults (512 wide, 8 heads, 4 encoder + 1 decoder
layers, 4-layer action encoder); ``--common_args`` changes them for both (about 1 s per training step
at batch 16 on one core of this project's 2-core Xeon at the defaults; ~0.3 s at
``--policy.dim_model=256 --policy.dim_feedforward=1024``). ``lerobot-eval`` of 50 PickCube episodes
takes ~2.5 min there.

    # the demo's PickCube data (make demo records it); defaults: 3000 steps, batch 16, S = chunk_size
    # 30, 10 actions executed per chunk, lr 1e-4
    python benchmarks/act_compare.py --root outputs/demo/data/PickCube-v1 --repo_id local/demo_PickCube_v1
    python benchmarks/act_compare.py ... --lrs 1e-4,3e-4          # small sweep, same values for each
    python benchmarks/act_compare.py ... --dry-run                # print the commands only
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import platform
import shlex
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from _machine import cpu_model  # benchmarks/_machine.py (the script's own folder is on sys.path)

logger = logging.getLogger("act_compare")

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent  # the venv's console scripts sit next to its interpreter
POLICIES = ("act", "act_histat")


@dataclass
class Run:
    policy: str
    lr: float
    train_cmd: list[str]
    eval_cmd: list[str]
    train_s: float | None = None
    eval_s: float | None = None
    successes: int | None = None
    n_episodes: int | None = None
    seeds: list[int] = field(default_factory=list)
    wilson_95: tuple[float, float] | None = None

    @property
    def name(self) -> str:
        return f"{self.policy}_lr{self.lr:g}"


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate (sound for small n and rates near 0 or 1)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="act_compare.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", required=True, help="LeRobotDataset root (e.g. outputs/demo/data/PickCube-v1)")
    p.add_argument("--repo_id", required=True, help="its repo id (e.g. local/demo_PickCube_v1)")
    p.add_argument("--policies", default=",".join(POLICIES), help="comma list out of: act, act_histat")
    p.add_argument("--tokenizer", default="histat", help="act_histat's --policy.tokenizer.type")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch_size", type=int, default=16)
    p.add_argument("--chunk_size", type=int, default=30,
                   help="ACT's chunk_size = the paper's S (30 on ManiSkill)")
    p.add_argument("--n_action_steps", type=int, default=10,
                   help="actions executed per predicted chunk (our PickCube demos are ~30 frames, so the "
                        "whole 30-step chunk would run an episode open loop)")
    p.add_argument("--lrs", default="1e-4",
                   help="comma list of --policy.optimizer_lr values, each run for every policy")
    p.add_argument("--seed", type=int, default=1000, help="training seed (same for every run)")
    p.add_argument("--eval_episodes", type=int, default=50)
    p.add_argument("--start_seed", type=int, default=100000, help="first evaluation seed (then +1 per episode)")
    p.add_argument("--eval_batch_size", type=int, default=10, help="parallel envs in lerobot-eval")
    p.add_argument("--env_type", default="maniskill")
    p.add_argument("--env_task", default="PickCube-v1")
    p.add_argument("--obs_type", default="state")
    p.add_argument("--device", default="cpu")
    p.add_argument("--num_workers", type=int, default=2)
    p.add_argument("--threads", type=int, default=None,
                   help="OMP_NUM_THREADS for every run (1 is much faster when other jobs share a 2-core machine)")
    p.add_argument("--common_args", default="", help="extra lerobot-train options for BOTH policies, "
                   "with '=' (e.g. --common_args='--policy.dim_model=256 --policy.dim_feedforward=1024')")
    p.add_argument("--histat_args", default="", help="extra lerobot-train options for act_histat only, "
                   "with '=' (e.g. --histat_args='--policy.tokenizer.lambda_temp=0.02')")
    p.add_argument("--work_dir", default="outputs/act_compare", help="train/eval outputs of every run")
    p.add_argument("--results", default=str(REPO / "results" / "act_compare.json"),
                   help="JSON result file; the markdown table goes next to it (.md)")
    p.add_argument("--fresh", action="store_true",
                   help="retrain even if a finished run with the same commands exists")
    p.add_argument("--dry-run", action="store_true", help="print the commands and exit")
    args = p.parse_args(argv)
    args.policies = [x.strip() for x in args.policies.split(",") if x.strip()]
    bad = sorted(set(args.policies) - set(POLICIES))
    if bad or not args.policies:
        p.error(f"--policies must be a comma list out of {POLICIES}, got {args.policies}")
    try:
        args.lrs = [float(x) for x in args.lrs.split(",") if x.strip()]
    except ValueError:
        p.error(f"--lrs must be a comma list of numbers, got {args.lrs!r}")
    if not args.lrs or min(args.lrs) <= 0:
        p.error(f"--lrs needs positive learning rates, got {args.lrs}")
    if not 1 <= args.n_action_steps <= args.chunk_size:
        p.error(f"--n_action_steps must be in [1, chunk_size={args.chunk_size}], got {args.n_action_steps}")
    for name in ("steps", "batch_size", "eval_episodes", "eval_batch_size"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    root = Path(args.root)
    if not (root / "meta" / "info.json").is_file():
        p.error(f"--root {root} is not a LeRobotDataset (no meta/info.json); record one with "
                "lerobot-histat-record --env.type=maniskill --env.task=PickCube-v1 --env.obs_type=state "
                f"--num_episodes=60 --root={root} --repo_id={args.repo_id}")
    return args


def train_cmd(args: argparse.Namespace, policy: str, lr: float, out: Path) -> list[str]:
    cmd = [
        str(BIN / "lerobot-train"), f"--policy.type={policy}",
        f"--dataset.repo_id={args.repo_id}", f"--dataset.root={args.root}",
        f"--policy.chunk_size={args.chunk_size}", f"--policy.n_action_steps={args.n_action_steps}",
        f"--policy.optimizer_lr={lr:g}", f"--policy.device={args.device}", "--policy.push_to_hub=false",
        "--wandb.enable=false", f"--steps={args.steps}", f"--batch_size={args.batch_size}",
        f"--save_freq={args.steps}", f"--log_freq={max(1, min(100, args.steps // 10))}",
        f"--num_workers={args.num_workers}", f"--seed={args.seed}", "--env_eval_freq=0",
        f"--output_dir={out}", f"--job_name={out.name}",
    ]
    if policy == "act_histat":
        cmd.append(f"--policy.tokenizer.type={args.tokenizer}")
        cmd += shlex.split(args.histat_args)
    return cmd + shlex.split(args.common_args)


def eval_cmd(args: argparse.Namespace, ckpt: Path, out: Path) -> list[str]:
    return [
        str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", f"--policy.device={args.device}",
        f"--env.type={args.env_type}", f"--env.task={args.env_task}", f"--env.obs_type={args.obs_type}",
        f"--eval.n_episodes={args.eval_episodes}",
        f"--eval.batch_size={min(args.eval_batch_size, args.eval_episodes)}",
        f"--seed={args.start_seed}", f"--output_dir={out}",
    ]


def _env(threads: int | None = None) -> dict[str, str]:
    env = dict(os.environ)
    env.update(HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", WANDB_MODE="disabled", TOKENIZERS_PARALLELISM="false")
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
    env.setdefault("MUJOCO_GL", "egl")
    env.setdefault("PYOPENGL_PLATFORM", "egl")
    return env


def run_logged(cmd: list[str], log: Path, threads: int | None = None) -> float:
    """Run ``cmd`` with its output in ``log``; wall seconds, or an error with the log's tail."""
    t0 = time.perf_counter()
    with open(log, "w") as f:
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=_env(threads), check=False).returncode
    wall = time.perf_counter() - t0
    if rc != 0:
        tail = log.read_text()[-4000:]
        raise RuntimeError(f"command failed (rc={rc}, log {log}):\n{shlex.join(cmd)}\n--- log tail ---\n{tail}")
    return wall


def read_eval(eval_dir: Path) -> tuple[int, int]:
    """(successes, episodes) from lerobot-eval's eval_info.json."""
    path = eval_dir / "eval_info.json"
    if not path.is_file():
        raise FileNotFoundError(f"lerobot-eval wrote no {path}")
    info = json.loads(path.read_text())
    successes = [bool(s) for task in info.get("per_task", []) for s in task["metrics"]["successes"]]
    if not successes:  # other layouts: only the aggregate
        overall = info.get("overall", info.get("aggregated", {}))
        n = int(overall["n_episodes"])
        return round(overall["pc_success"] * n / 100), n
    return sum(successes), len(successes)


def execute(run: Run, run_dir: Path, args: argparse.Namespace) -> Run:
    """Train + evaluate one run, or reuse a finished one with identical commands."""
    record = run_dir / "run.json"
    if record.is_file() and not args.fresh:
        old = json.loads(record.read_text())
        same = old.get("train_cmd") == run.train_cmd and old.get("eval_cmd") == run.eval_cmd
        if same and old.get("successes") is not None:
            logger.info("%s: reusing the finished run in %s", run.name, run_dir)
            old["wilson_95"] = tuple(old["wilson_95"])
            return Run(**old)
    run_dir.mkdir(parents=True, exist_ok=True)
    for sub in ("train", "eval"):  # lerobot-train refuses an existing output_dir without --resume
        target = run_dir / sub
        if target.exists():
            subprocess.run(["rm", "-rf", str(target)], check=True)
    logger.info("%s: training\n  %s", run.name, shlex.join(run.train_cmd))
    run.train_s = run_logged(run.train_cmd, run_dir / "train.log", args.threads)
    logger.info("%s: trained in %.0f s; evaluating\n  %s", run.name, run.train_s, shlex.join(run.eval_cmd))
    run.eval_s = run_logged(run.eval_cmd, run_dir / "eval.log", args.threads)
    run.successes, run.n_episodes = read_eval(run_dir / "eval")
    # lerobot-eval seeds episode i of the run with --seed + i (batches of envs take consecutive seeds).
    run.seeds = [args.start_seed + i for i in range(run.n_episodes)]
    run.wilson_95 = wilson(run.successes, run.n_episodes)
    record.write_text(json.dumps(asdict(run), indent=2))
    logger.info("%s: %d/%d successes (%.0f s eval)", run.name, run.successes, run.n_episodes, run.eval_s)
    return run


def machine() -> dict:
    try:
        import torch

        torch_version = torch.__version__
        gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    except Exception:  # noqa: BLE001
        torch_version, gpu = None, None
    try:
        git = subprocess.run(["git", "-C", str(REPO), "describe", "--always", "--dirty"], capture_output=True,
                             text=True, timeout=10, check=False).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        git = "unknown"
    from importlib import metadata

    return {
        "cpu": cpu_model(platform.processor() or "unknown"), "cores": os.cpu_count(), "gpu": gpu,
        "load_average_1_5_15min": list(os.getloadavg()), "platform": platform.platform(),
        "python": platform.python_version(), "torch": torch_version, "lerobot": metadata.version("lerobot"),
        "git": git,
    }


def markdown(result: dict) -> str:
    s = result["settings"]
    m = result["machine"]
    shared = f", shared options `{s['common_args']}`" if s["common_args"] else ""
    tok_opts = f" (`{s['histat_args']}`)" if s["histat_args"] else ""
    last_seed = s["start_seed"] + s["eval_episodes"] - 1
    load = ", ".join(f"{x:.1f}" for x in m["load_average_1_5_15min"])
    lines = [
        "# ACT vs ACT + HiST-AT (`benchmarks/act_compare.py`)",
        "",
        (f"Dataset `{s['repo_id']}` ({s['root']}); {s['env_type']} `{s['env_task']}` ({s['obs_type']} "
         f"observations). Both policies: {s['steps']} steps, batch {s['batch_size']}, chunk_size "
         f"{s['chunk_size']}, n_action_steps {s['n_action_steps']}, training seed {s['seed']}, OMP_NUM_THREADS "
         f"{s['threads'] or 'unset'}{shared}. Evaluation: {s['eval_episodes']} episodes on seeds "
         f"{s['start_seed']}..{last_seed} (the same for every run). act_histat's tokenizer: "
         f"`{s['tokenizer']}`{tok_opts}."),
        "",
        (f"Machine: {m['cpu']}, {m['cores']} cores, GPU {m['gpu'] or 'none'}, device `{s['device']}`; load "
         f"average {load} at the end; torch {m['torch']}, lerobot {m['lerobot']}, git {m['git']}; finished "
         f"{result['finished_utc']}."),
        "",
        "| policy | lr | success | rate | 95% Wilson | train wall | eval wall |",
        "|---|---|---|---|---|---|---|",
    ]
    best = {p: max((r for r in result["runs"] if r["policy"] == p), key=lambda r: r["successes"])["name"]
            for p in {r["policy"] for r in result["runs"]}}
    for r in result["runs"]:
        lo, hi = r["wilson_95"]
        mark = " (best)" if len(result["settings"]["lrs"]) > 1 and best[r["policy"]] == r["name"] else ""
        label = r["policy"] + (f" + {s['tokenizer']}" if r["policy"] == "act_histat" else " (cVAE)")
        lines.append(f"| {label}{mark} | {r['lr']:g} | {r['successes']}/{r['n_episodes']} | "
                     f"{100 * r['successes'] / r['n_episodes']:.0f}% | {100 * lo:.0f}-{100 * hi:.0f}% | "
                     f"{r['train_s'] / 60:.1f} min | {r['eval_s'] / 60:.1f} min |")
    lines += ["", "Commands:", ""]
    for r in result["runs"]:
        lines += [f"- `{r['name']}`:", "  ```", f"  {shlex.join(r['train_cmd'])}",
                  f"  {shlex.join(r['eval_cmd'])}", "  ```"]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict | None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    args = parse_args(argv)
    work = Path(args.work_dir).resolve()
    runs = []
    for policy in args.policies:
        for lr in args.lrs:
            run_dir = work / f"{policy}_lr{lr:g}"
            runs.append((Run(policy, lr, train_cmd(args, policy, lr, run_dir / "train"),
                             eval_cmd(args, run_dir / "train" / "checkpoints" / "last" / "pretrained_model",
                                      run_dir / "eval")), run_dir))
    if args.dry_run:
        for run, _ in runs:
            print(f"# {run.name}\n{shlex.join(run.train_cmd)}\n{shlex.join(run.eval_cmd)}\n")
        return None
    t0 = time.perf_counter()
    done = [execute(run, run_dir, args) for run, run_dir in runs]
    settings = {k: v for k, v in vars(args).items() if k not in ("dry_run", "fresh")}
    result = {
        "settings": settings,
        "machine": machine(),
        "finished_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "total_wall_s": time.perf_counter() - t0,
        "command": shlex.join([sys.executable, *(sys.argv if argv is None else ["act_compare.py", *argv])]),
        "runs": [{**asdict(r), "name": r.name} for r in done],
    }
    out = Path(args.results)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    out.with_suffix(".md").write_text(markdown(result))
    print(markdown(result))
    logger.info("wrote %s and %s", out, out.with_suffix(".md"))
    return result


if __name__ == "__main__":
    main()
