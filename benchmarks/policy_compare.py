"""Policies side by side on the same recorded demonstrations, through LeRobot's real CLIs.

Policies (``--policies``, any of):

- ``icrt_histat``: ICRT with the HiST-AT tokenizer, prompted by a demonstration (the demo's settings,
  read from ``configs/icrt_histat_cpu.args`` at run time: its ``--policy.*`` and ``--batch_size`` lines);
- ``bc_transformer``: the same code and settings with ``--policy.use_prompt=false`` (no prompt);
- ``act``: LeRobot's own ACT (cVAE encoder + KL term), ``--chunk_size``/``--n_action_steps`` chunking;
- ``act_histat``: the same ACT with its cVAE encoder replaced by a tokenizer (``--tokenizer``).

For each policy and each learning rate of ``--lrs`` (the same values for every policy, set through
``--policy.optimizer_lr`` and each policy's own optimizer preset: ACT keeps LeRobot's AdamW preset with
its separate ``optimizer_lr_backbone``, icrt_histat keeps its tokenizer's own ``tokenizer_lr`` group),
this script

1. runs ``lerobot-train`` with the same data, training seed and shared options (``--common_args``) for
   every policy, for either ``--steps N`` each, or the same wall-clock budget ``--train_minutes M``:
   a short calibration ``lerobot-train`` per policy (``--calibration_steps``, no checkpoint) measures
   its seconds per step from LeRobot's log (``updt_s + data_s``, first log window skipped as warm-up),
   and the policy then trains ``round(M * 60 / sec_per_step)`` steps;
2. runs ``lerobot-eval`` on the last checkpoint: ``--eval_episodes`` episodes (default 50) on the seeds
   ``start_seed, start_seed + 1, ...`` (default 100000, ``lerobot_histat.seeds``' validation range),
   identical for every run; with ``--select_episodes K`` also on K episodes from ``--select_start_seed``
   (a disjoint seed set, default 200000: the retired ``test_2026`` range) on which each policy's learning
   rate is chosen;
3. records success counts, 95% Wilson intervals, the exact commands, wall-clock of training and
   evaluation, and the training compute (``updt_s + data_s``) each run's own log reports.

It writes ``--results`` (default ``results/policy_compare.json``) and a markdown table next to it
(``.md``), with the machine (``lerobot_histat.bench.machine``), load averages and git revision. Finished calibrations,
trainings and evaluations are kept in ``--work_dir`` and reused when the script is rerun with the same
commands (``--fresh`` redoes them), so ``--select_episodes`` can be added later without retraining.

Choosing each policy's best lr on the evaluation seeds themselves (``--select_episodes 0``, the default)
is optimistic for every policy alike; ``--select_episodes 20`` chooses on other seeds and reports the
chosen lr's result on the main seeds.

``--parallel P`` runs up to P train/eval jobs at once, each with ``OMP_NUM_THREADS=--threads`` (default:
cores / P when P > 1). On a 2-core machine ``--parallel 2 --threads 1`` is the efficient setting.
Calibrations run P at a time as well, so that each is timed on a machine shared as the real runs share
it (a last round with fewer than P is padded with a companion calibration whose timing is dropped).
Other load on the machine changes the seconds per step: the calibration records the load average, and
each run's own ``train_compute_s`` shows how equal the budgets came out.

    # the issue "HiST-AT vs ACT vs BC-Transformer, same wall-clock, fair lr sweep" on the demo's data
    python benchmarks/policy_compare.py --root outputs/demo/data/PickCube-v1 \\
        --repo_id local/demo_PickCube_v1 --policies icrt_histat,bc_transformer,act --train_minutes 30 \\
        --lrs 3e-5,1e-4,3e-4 --select_episodes 20 --parallel 2 --threads 1
    # ACT vs ACT + HiST-AT, same steps and chunking (the former benchmarks/act_compare.py)
    python benchmarks/policy_compare.py ... --policies act,act_histat --steps 3000 \\
        --results results/act_compare.json
    python benchmarks/policy_compare.py ... --dry-run                # print the commands only
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shlex
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from pathlib import Path

from lerobot_histat.bench.compare_report import choose, markdown
from lerobot_histat.bench.compare_runs import (
    Calibration, Run, budget_steps, cached_calibration, calibrate, execute, utc_now,
)
from lerobot_histat.bench.machine import machine_info
from lerobot_histat.seeds import first_seed

logger = logging.getLogger("policy_compare")

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent  # the venv's console scripts sit next to its interpreter
ICRT_ARGS_FILE = REPO / "configs" / "icrt_histat_cpu.args"
POLICIES = ("icrt_histat", "bc_transformer", "act", "act_histat")
POLICY_TYPE = {"icrt_histat": "icrt_histat", "bc_transformer": "icrt_histat", "act": "act",
               "act_histat": "act_histat"}
ICRT_FAMILY = ("icrt_histat", "bc_transformer")
ACT_FAMILY = ("act", "act_histat")
DEFAULT_TASK = {"maniskill": "PickCube-v1", "robosuite": "Lift"}
# Options the script sets itself; extra option strings may not change them (the value is its own flag).
RESERVED_TRAIN = {
    "--policy.type": "--policies", "--policy.optimizer_lr": "--lrs", "--steps": "--steps/--train_minutes",
    "--save_freq": "--steps", "--log_freq": "--steps", "--save_checkpoint": "(calibration only)",
    "--output_dir": "--work_dir", "--job_name": "--work_dir", "--dataset.repo_id": "--repo_id",
    "--dataset.root": "--root", "--seed": "--seed", "--policy.device": "--device",
    "--num_workers": "--num_workers", "--env_eval_freq": "(always 0: lerobot-eval evaluates)",
    "--env.type": "--env_type", "--env.task": "--env_task", "--env.robot": "--env_robot",
    "--env.obs_type": "--obs_type", "--policy.push_to_hub": "(always false)",
}
RESERVED_EVAL = {
    "--policy.path": "(the run's checkpoint)", "--policy.device": "--device", "--seed": "--start_seed",
    "--eval.n_episodes": "--eval_episodes", "--eval.batch_size": "--eval_batch_size",
    "--output_dir": "--work_dir", "--env.type": "--env_type", "--env.task": "--env_task",
    "--env.robot": "--env_robot", "--env.obs_type": "--obs_type",
}
# The icrt args file's options that the script owns (every run sets them itself).
FILE_SKIP = ("--policy.type", "--policy.device", "--policy.push_to_hub", "--policy.optimizer_lr")
CALIBRATED = "<calibrated>"  # --steps placeholder in --dry-run before a calibration has run


# --- options -----------------------------------------------------------------------------------------
def parse_options(text: str, what: str, reserved: dict[str, str] | None = None) -> list[tuple[str, str]]:
    """``--key=value`` tokens of an option string as (key, value) pairs; a clear error otherwise."""
    pairs = []
    for tok in shlex.split(text, comments=True):
        if not tok.startswith("--") or "=" not in tok:
            raise ValueError(f"{what}: {tok!r} is not a --key=value option; write each option with '=' "
                             "(e.g. --policy.dim_model=256)")
        key, value = tok.split("=", 1)
        if reserved and key in reserved:
            raise ValueError(f"{what}: {key} is set by the script for every run; use {reserved[key]} instead")
        pairs.append((key, value))
    return pairs


def merge(*groups: list[tuple[str, str]]) -> list[str]:
    """One ``--key=value`` per key; a later group's value wins but the key keeps its first position."""
    merged: dict[str, str] = {}
    for group in groups:
        for key, value in group:
            merged[key] = value
    return [f"{k}={v}" for k, v in merged.items()]


def read_icrt_args(path: Path) -> tuple[list[tuple[str, str]], int | None]:
    """The demo's ``--policy.*`` options and ``--batch_size`` from an ``.args`` file (read at run time:
    the file is the single place the demo's settings live). Options the script owns are left out."""
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: pass --icrt_args_file with the icrt_histat options "
                                "(one --key=value a line, as configs/icrt_histat_cpu.args)")
    opts, batch = [], None
    for key, value in parse_options(path.read_text(), str(path)):
        if key == "--batch_size":
            batch = int(value)
        elif key.startswith("--policy.") and key not in FILE_SKIP:
            opts.append((key, value))
    return opts, batch


def policy_defaults(args: argparse.Namespace, policy: str) -> list[tuple[str, str]]:
    """Each policy's own options before the shared and per-policy extras."""
    if policy in ICRT_FAMILY:
        opts = [(k, args.tokenizer if k == "--policy.tokenizer.type" else v)
                for k, v in args.icrt_file_options]
        if "--policy.tokenizer.type" not in dict(opts):
            opts.append(("--policy.tokenizer.type", args.tokenizer))
        if policy == "bc_transformer":
            opts.append(("--policy.use_prompt", "false"))
        return opts
    opts = [("--policy.chunk_size", str(args.chunk_size)),
            ("--policy.n_action_steps", str(args.n_action_steps))]
    if policy == "act_histat":
        opts.append(("--policy.tokenizer.type", args.tokenizer))
    return opts


def env_options(args: argparse.Namespace) -> list[tuple[str, str]]:
    opts = [("--env.type", args.env_type), ("--env.task", args.env_task), ("--env.obs_type", args.obs_type)]
    if args.env_robot:
        opts.append(("--env.robot", args.env_robot))
    return opts + args.env_options


def train_cmd(args: argparse.Namespace, policy: str, lr: float, out: Path, steps: int | str,
              calibration: bool = False) -> list[str]:
    if isinstance(steps, int):
        log_freq = max(1, steps // 4) if calibration else max(1, min(100, steps // 10))
    else:  # dry-run placeholder
        log_freq = "<steps/10, at most 100>"
    head = [("--policy.type", POLICY_TYPE[policy]), ("--dataset.repo_id", args.repo_id),
            ("--dataset.root", str(args.root))]
    own = [("--batch_size", str(args.batch_size))]
    fixed = [("--policy.optimizer_lr", f"{lr:g}"), ("--policy.device", args.device),
             ("--policy.push_to_hub", "false"), ("--wandb.enable", "false"), ("--steps", str(steps)),
             ("--save_freq", str(steps)), ("--log_freq", str(log_freq)),
             ("--num_workers", str(args.num_workers)),
             ("--seed", str(args.seed)), ("--env_eval_freq", "0"),
             ("--output_dir", str(out)), ("--job_name", out.parent.name if out.name == "train" else out.name)]
    if calibration:
        fixed.append(("--save_checkpoint", "false"))  # calibrations leave no checkpoint behind
    return [str(BIN / "lerobot-train"),
            *merge(head, policy_defaults(args, policy), own, args.common_options, args.policy_options[policy],
                   fixed, env_options(args))]


def eval_cmd(args: argparse.Namespace, ckpt: Path, out: Path, n_episodes: int, start_seed: int) -> list[str]:
    return [str(BIN / "lerobot-eval"),
            *merge([("--policy.path", str(ckpt)), ("--policy.device", args.device)], env_options(args),
                   [("--eval.n_episodes", str(n_episodes)),
                    ("--eval.batch_size", str(min(args.eval_batch_size, n_episodes))),
                    ("--seed", str(start_seed)), ("--output_dir", str(out))], args.eval_options)]


def calibration_log_freq(calibration_steps: int) -> int:
    return max(1, calibration_steps // 4)


# --- CLI ---------------------------------------------------------------------------------------------
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="policy_compare.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", required=True, help="LeRobotDataset root (e.g. outputs/demo/data/PickCube-v1)")
    p.add_argument("--repo_id", required=True, help="its repo id (e.g. local/demo_PickCube_v1)")
    p.add_argument("--policies", default="icrt_histat,bc_transformer,act",
                   help=f"comma list out of: {', '.join(POLICIES)} (bc_transformer = icrt_histat with "
                        "--policy.use_prompt=false)")
    p.add_argument("--tokenizer", default="histat",
                   help="--policy.tokenizer.type of icrt_histat, bc_transformer and act_histat")
    budget = p.add_mutually_exclusive_group()
    budget.add_argument("--steps", type=int, default=None, help="training steps, the same for every policy "
                        "(default 3000 unless --train_minutes)")
    budget.add_argument("--train_minutes", type=float, default=None,
                        help="the same training wall-clock for every policy: steps = round(minutes * 60 / "
                             "calibrated seconds per step), per policy")
    p.add_argument("--calibration_steps", type=int, default=40,
                   help="steps of the calibration run per policy with --train_minutes (4 log windows, the "
                        "first skipped as warm-up)")
    p.add_argument("--batch_size", type=int, default=None,
                   help="batch for every policy (default: --batch_size of --icrt_args_file, else 16); one "
                        "policy's own via --<policy>_args='--batch_size=...'")
    p.add_argument("--chunk_size", type=int, default=30,
                   help="act/act_histat: ACT's chunk_size = the paper's S (30 on ManiSkill)")
    p.add_argument("--n_action_steps", type=int, default=10,
                   help="act/act_histat: actions executed per predicted chunk (our PickCube demos are ~30 "
                        "frames, so the whole 30-step chunk would run an episode open loop)")
    p.add_argument("--icrt_args_file", default=str(ICRT_ARGS_FILE),
                   help="icrt_histat/bc_transformer take its --policy.* and --batch_size lines")
    p.add_argument("--lrs", default="1e-4",
                   help="comma list of --policy.optimizer_lr values, each run for every policy")
    p.add_argument("--seed", type=int, default=1000, help="training seed (same for every run)")
    p.add_argument("--eval_episodes", type=int, default=50)
    p.add_argument("--start_seed", type=int, default=first_seed("validation"),
                   help="first evaluation seed (then +1 per episode; default: lerobot_histat.seeds' validation range)")
    p.add_argument("--select_episodes", type=int, default=0,
                   help="K > 0: choose each policy's lr on K episodes of other seeds (--select_start_seed), "
                        "report its result on the main seeds; 0: best on the main seeds (optimistic)")
    # the seeds this benchmark's lr choices were made on from the start (a choice may use a retired range;
    # a reported figure may not)
    p.add_argument("--select_start_seed", type=int, default=first_seed("test_2026"),
                   help="first lr-selection seed (default: lerobot_histat.seeds' retired test_2026 range, "
                        "where this benchmark always chose)")
    p.add_argument("--eval_batch_size", type=int, default=10, help="parallel envs in lerobot-eval")
    p.add_argument("--env_type", default="maniskill", choices=sorted(DEFAULT_TASK))
    p.add_argument("--env_task", default=None, help="default: PickCube-v1 (maniskill), Lift (robosuite)")
    p.add_argument("--env_robot", default=None, help="robosuite's --env.robot (Panda, UR5e)")
    p.add_argument("--obs_type", default="state")
    p.add_argument("--env_args", default="", help="more --env.* options for lerobot-train and lerobot-eval")
    p.add_argument("--eval_args", default="", help="more lerobot-eval options")
    p.add_argument("--device", default="cpu")
    p.add_argument("--num_workers", type=int, default=2)
    p.add_argument("--parallel", type=int, default=1, help="train/eval jobs at once")
    p.add_argument("--threads", type=int, default=None,
                   help="OMP_NUM_THREADS of every job (default: cores / --parallel when --parallel > 1, else "
                        "unset); 1 is much faster when other jobs share a 2-core machine")
    p.add_argument("--common_args", default="", help="extra lerobot-train options for EVERY policy, with '=' "
                   "(e.g. --common_args='--policy.optimizer_weight_decay=1e-4')")
    for policy in POLICIES:
        # --histat_args: act_compare.py's name for act_histat's options
        names = [f"--{policy}_args"] + (["--histat_args"] if policy == "act_histat" else [])
        p.add_argument(*names, dest=f"{policy}_args", default="",
                       help=f"extra lerobot-train options for {policy} only (after --common_args)")
    p.add_argument("--work_dir", default="outputs/policy_compare", help="train/eval outputs of every run")
    p.add_argument("--results", default=str(REPO / "results" / "policy_compare.json"),
                   help="JSON result file; the markdown table goes next to it (.md)")
    p.add_argument("--fresh", action="store_true",
                   help="recalibrate, retrain and re-evaluate even where finished runs with the same "
                        "commands exist")
    p.add_argument("--dry-run", action="store_true", help="print the commands and exit")
    args = p.parse_args(argv)

    args.policies = [x.strip() for x in args.policies.split(",") if x.strip()]
    bad = sorted(set(args.policies) - set(POLICIES))
    if bad or not args.policies or len(set(args.policies)) != len(args.policies):
        p.error(f"--policies must be a comma list of distinct names out of {POLICIES}, got {args.policies}")
    try:
        args.lrs = [float(x) for x in args.lrs.split(",") if x.strip()]
    except ValueError:
        p.error(f"--lrs must be a comma list of numbers, got {args.lrs!r}")
    if not args.lrs or min(args.lrs) <= 0 or len({f"{x:g}" for x in args.lrs}) != len(args.lrs):
        p.error(f"--lrs needs distinct positive learning rates, got {args.lrs}")
    if args.steps is None and args.train_minutes is None:
        args.steps = 3000
    if args.train_minutes is not None and args.train_minutes <= 0:
        p.error(f"--train_minutes must be > 0, got {args.train_minutes}")
    if args.train_minutes is not None and args.calibration_steps < 8:
        p.error("--calibration_steps must be >= 8 (4 log windows, the first skipped), got "
                f"{args.calibration_steps}")
    for name in ("steps", "eval_episodes", "eval_batch_size", "parallel"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            p.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    if not 1 <= args.n_action_steps <= args.chunk_size:
        p.error(f"--n_action_steps must be in [1, chunk_size={args.chunk_size}], got {args.n_action_steps}")
    if args.select_episodes < 0:
        p.error(f"--select_episodes must be >= 0, got {args.select_episodes}")
    main_seeds = range(args.start_seed, args.start_seed + args.eval_episodes)
    select_seeds = range(args.select_start_seed, args.select_start_seed + args.select_episodes)
    if args.select_episodes and set(main_seeds) & set(select_seeds):
        p.error(f"the lr-selection seeds {select_seeds.start}..{select_seeds.stop - 1} overlap the "
                f"evaluation seeds {main_seeds.start}..{main_seeds.stop - 1}: move --select_start_seed")
    args.env_task = args.env_task or DEFAULT_TASK[args.env_type]
    if args.env_robot and args.env_type != "robosuite":
        p.error(f"--env_robot is robosuite's --env.robot; the {args.env_type} tasks here have the Panda only")
    if args.threads is None and args.parallel > 1:
        args.threads = max(1, (os.cpu_count() or 1) // args.parallel)

    try:
        args.common_options = parse_options(args.common_args, "--common_args", RESERVED_TRAIN)
        args.policy_options = {
            pol: parse_options(getattr(args, f"{pol}_args"), f"--{pol}_args", RESERVED_TRAIN)
            for pol in POLICIES}
        reserved_env = {k: v for k, v in RESERVED_TRAIN.items() if k.startswith("--env.")}
        args.env_options = parse_options(args.env_args, "--env_args", reserved_env)
        if any(not k.startswith("--env.") for k, _ in args.env_options):
            raise ValueError(f"--env_args takes --env.* options only, got {args.env_args!r}; put others into "
                             "--common_args (lerobot-train) or --eval_args (lerobot-eval)")
        args.eval_options = parse_options(args.eval_args, "--eval_args", RESERVED_EVAL)
        args.icrt_file_options, file_batch = read_icrt_args(Path(args.icrt_args_file))
    except (ValueError, FileNotFoundError) as e:
        p.error(str(e))
    args.batch_size = args.batch_size or file_batch or 16
    if args.batch_size < 1:
        p.error(f"--batch_size must be >= 1, got {args.batch_size}")

    args.root = Path(args.root)
    if not (args.root / "meta" / "info.json").is_file():
        robot = f" --env.robot={args.env_robot}" if args.env_robot else ""
        p.error(f"--root {args.root} is not a LeRobotDataset (no meta/info.json); record one with "
                f"lerobot-histat-record --env.type={args.env_type} --env.task={args.env_task}{robot} "
                f"--env.obs_type={args.obs_type} --num_episodes=60 --root={args.root} "
                f"--repo_id={args.repo_id}")
    return args


# --- main --------------------------------------------------------------------------------------------
def _pool(jobs: list, fn, parallel: int) -> list:
    """``fn(job)`` for every job, ``parallel`` at a time; each result or the exception it raised."""
    def safe(job):
        try:
            return fn(job)
        except Exception as e:  # noqa: BLE001 -- one failed run must not stop the others
            return e

    with ThreadPoolExecutor(max_workers=parallel) as pool:
        return list(pool.map(safe, jobs))


def plan_runs(args: argparse.Namespace, work: Path, steps: dict[str, int | str]) -> list[tuple[Run, Path]]:
    runs = []
    for policy in args.policies:
        for lr in args.lrs:
            run_dir = work / f"{policy}_lr{lr:g}"
            ckpt = run_dir / "train" / "checkpoints" / "last" / "pretrained_model"
            run = Run(policy, lr, steps[policy],
                      train_cmd(args, policy, lr, run_dir / "train", steps[policy]),
                      eval_cmd(args, ckpt, run_dir / "eval", args.eval_episodes, args.start_seed))
            if args.select_episodes:
                run.select_cmd = eval_cmd(args, ckpt, run_dir / "select", args.select_episodes,
                                          args.select_start_seed)
            runs.append((run, run_dir))
    return runs


def main(argv: list[str] | None = None) -> dict | None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    args = parse_args(argv)
    work = Path(args.work_dir).resolve()
    t0 = time.perf_counter()
    load_start = list(os.getloadavg())
    failed: list[dict] = []
    if any(p in ICRT_FAMILY for p in args.policies):
        logger.info("icrt_histat/bc_transformer options from %s: %s (batch %d for every policy)",
                    args.icrt_args_file, " ".join(f"{k}={v}" for k, v in args.icrt_file_options),
                    args.batch_size)

    calibrations: dict[str, Calibration] = {}
    if args.train_minutes is not None:
        log_freq = calibration_log_freq(args.calibration_steps)
        for policy in args.policies:  # lr does not change the cost of a step: the first one calibrates
            cal_dir = work / f"calibrate_{policy}"
            calibrations[policy] = Calibration(
                policy, train_cmd(args, policy, args.lrs[0], cal_dir / "train", args.calibration_steps,
                                  calibration=True), args.calibration_steps, log_freq)
    if args.dry_run:
        steps = {}
        for policy, cal in calibrations.items():
            cached = cached_calibration(cal, work / f"calibrate_{policy}", args)
            steps[policy] = budget_steps(args.train_minutes, cached["sec_per_step"]) if cached else CALIBRATED
            state = f"cached: {steps[policy]} steps" if cached else "to run"
            print(f"# calibrate {policy} ({state})\n{shlex.join(cal.cmd)}\n")
        for run, _ in plan_runs(args, work, {p: steps.get(p, args.steps) for p in args.policies}):
            cmds = [run.train_cmd, run.eval_cmd] + ([run.select_cmd] if run.select_cmd else [])
            print(f"# {run.name}\n" + "\n".join(shlex.join(c) for c in cmds) + "\n")
        return None

    steps: dict[str, int | str] = {p: args.steps for p in args.policies}
    if calibrations:
        logger.info("calibrating %d policies (%d steps each, %d at once)", len(calibrations),
                    args.calibration_steps, args.parallel)
        jobs = [(c, work / f"calibrate_{c.policy}", True) for c in calibrations.values()]
        # The runs train P at a time, so each calibration should share the machine with P - 1 others:
        # pad the last round with companion calibrations whose timings are thrown away.
        to_run = [c for c, d, _ in jobs if not cached_calibration(c, d, args)]
        for i in range((-len(to_run)) % args.parallel if to_run else 0):
            base = to_run[i % len(to_run)]
            comp_dir = work / f"calibrate_{base.policy}_companion"
            comp = Calibration(base.policy, train_cmd(args, base.policy, args.lrs[0], comp_dir / "train",
                                                      args.calibration_steps, calibration=True),
                               args.calibration_steps, base.log_freq)
            jobs.append((comp, comp_dir, False))
            logger.info("calibration companion: %s again, so the last calibrations also run %d at once",
                        base.policy, args.parallel)
        outcomes = _pool(jobs, lambda job: calibrate(job[0], job[1], args, reuse=job[2]), args.parallel)
        for (comp, _, _), out in zip(jobs[len(calibrations):], outcomes[len(calibrations):], strict=True):
            if isinstance(out, Exception):  # only company: the budget does not depend on it
                logger.warning("calibration companion %s failed (ignored): %s", comp.policy, out)
        for policy, out in zip(list(calibrations), outcomes[:len(calibrations)], strict=True):
            if isinstance(out, Exception):
                failed.append({"name": f"calibrate_{policy}", "error": str(out)})
                logger.error("calibration %s failed: %s", policy, out)
                steps[policy] = CALIBRATED
                continue
            out.train_minutes = args.train_minutes
            out.steps = budget_steps(args.train_minutes, out.sec_per_step)
            calibrations[policy], steps[policy] = out, out.steps
            logger.info("%s: %.3f s/step -> %d steps for %g min", policy, out.sec_per_step, out.steps,
                        args.train_minutes)

    planned = plan_runs(args, work, steps)
    todo = [(run, d) for run, d in planned if isinstance(run.steps, int)]
    for run, _ in planned:
        if not isinstance(run.steps, int):
            run.error = f"calibration of {run.policy} failed"
    logger.info("%d runs (%s x lr %s), %d at once", len(todo), ",".join(args.policies),
                ",".join(f"{x:g}" for x in args.lrs), args.parallel)
    counter, lock = [0], threading.Lock()

    def one(job):
        run, run_dir = job
        done = execute(run, run_dir, args)
        with lock:
            counter[0] += 1
            logger.info("[%d/%d runs done] %s", counter[0], len(todo), run.name)
        return done

    for (run, _), out in zip(todo, _pool(todo, one, args.parallel), strict=True):
        if isinstance(out, Exception):
            run.error = str(out)
            failed.append({"name": run.name, "error": str(out)})
            logger.error("%s failed: %s", run.name, out)

    internal = ("common_options", "policy_options", "env_options", "eval_options", "icrt_file_options",
                "dry_run", "fresh")
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k not in internal}
    settings["policy_defaults"] = {
        p: merge(policy_defaults(args, p), [("--batch_size", str(args.batch_size))]) for p in args.policies}
    settings["icrt_args_file_options"] = [f"{k}={v}" for k, v in args.icrt_file_options]
    result = {
        "settings": settings,
        "machine": machine_info(),
        "load_average_at_start": load_start,
        "finished_utc": utc_now(),
        "total_wall_s": time.perf_counter() - t0,
        "command": shlex.join([sys.executable, "benchmarks/policy_compare.py",
                               *(sys.argv[1:] if argv is None else argv)]),
        "calibrations": {p: asdict(c) for p, c in calibrations.items()},
        "runs": [{**asdict(r), "name": r.name} for r, _ in planned],
        "chosen": {p: r["name"] for p, r in choose([{**asdict(r), "name": r.name} for r, _ in planned],
                                                    bool(args.select_episodes)).items()},
        "chosen_on": "selection seeds" if args.select_episodes else "evaluation seeds (optimistic)",
        "failed": failed,
    }
    out = Path(args.results)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    out.with_suffix(".md").write_text(markdown(result))
    print(markdown(result))
    logger.info("wrote %s and %s", out, out.with_suffix(".md"))
    if failed:
        logger.error("%d job(s) failed: %s (logs under %s)", len(failed),
                     ", ".join(f["name"] for f in failed), work)
    return result


if __name__ == "__main__":
    sys.exit(1 if (main() or {}).get("failed") else 0)
