"""Learning curve of the demo configuration: success and action error against training steps.

One ``lerobot-train`` run with the demo's settings (``examples/demo.sh`` defaults, or ``--train-args``)
that saves a checkpoint every ``--every`` steps; then, for each checkpoint,

- **success** on ``--episodes`` new episodes (seeds from ``--seed``) with ``lerobot-eval`` (subprocess),
  with its 95% Wilson interval;
- **validation action error**: the policy's L1 on held-out demonstrations recorded with other seeds
  (``--val-episodes``, seeds from 50000), through the checkpoint's own pre-processor;
- **training action error**: the ``l1_loss`` lerobot-train logs (mean over the log window).

Writes ``results/learning_curve.json`` and ``results/learning_curve.png``.

    python benchmarks/learning_curve.py                         # PickCube, the demo's settings
    python benchmarks/learning_curve.py --env-type robosuite --task Lift --robot UR5e
    # read the curve off a finished `make demo` run (it saves a checkpoint every 500 steps)
    python benchmarks/learning_curve.py --train-dir outputs/demo/train_PickCube-v1_histat
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

from lerobot_histat.bench.machine import cpu_model
from lerobot_histat.metrics.stats import wilson
from lerobot_histat.seeds import first_seed

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def env_args(a) -> list[str]:
    out = [f"--env.type={a.env_type}", f"--env.task={a.task}", "--env.obs_type=state"]
    if a.robot:
        out.append(f"--env.robot={a.robot}")
    return out


def record(a, root: Path, repo_id: str, episodes: int, seed: int) -> None:
    if (root / "meta" / "info.json").is_file():
        return
    subprocess.run([str(BIN / "lerobot-histat-record"), *env_args(a), f"--num_episodes={episodes}", f"--root={root}",
                    f"--repo_id={repo_id}", f"--seed={seed}"], check=True, stdout=subprocess.DEVNULL)


def demo_train_args() -> list[str]:
    """The policy/optimisation options of the demo (configs/icrt_histat_cpu.args, without run bookkeeping)."""
    keep = ("--policy.", "--batch_size=", "--num_workers=")
    return [ln.strip() for ln in (REPO / "configs" / "icrt_histat_cpu.args").read_text().splitlines()
            if ln.strip().startswith(keep) and not ln.strip().startswith("--policy.push_to_hub")]


def demo_steps(env_type: str) -> int:
    """The demo's training steps, as examples/demo.sh reads them: the last ``--steps`` of its args files."""
    files = ["icrt_histat_cpu.args"] + (["icrt_histat_cpu_lift.args"] if env_type == "robosuite" else [])
    steps = [ln.split("=", 1)[1] for f in files for ln in (REPO / "configs" / f).read_text().splitlines()
             if ln.strip().startswith("--steps=")]
    return int(steps[-1])


def train_config(train_dir: Path) -> dict:
    """The TrainPipelineConfig lerobot-train saved with its last checkpoint."""
    return json.loads((train_dir / "checkpoints" / "last" / "pretrained_model" / "train_config.json").read_text())


def val_l1(ckpt: Path, root: Path, repo_id: str) -> float:
    """Mean action L1 (normalised units, as the training loss) on every window of a held-out dataset."""
    import torch
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import make_pre_post_processors

    import lerobot_policy_icrt_histat  # noqa: F401
    from lerobot_histat.policies.icrt_histat import ICRTHistatPolicy, find_context_step

    policy = ICRTHistatPolicy.from_pretrained(ckpt)
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    # Prompts for the held-out windows come from the held-out demonstrations themselves (other episodes).
    find_context_step(pre).use_dataset(repo_id, root)
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    ds = LeRobotDataset(repo_id, root=root, delta_timestamps=resolve_delta_timestamps(policy.config, meta))
    loader = torch.utils.data.DataLoader(ds, batch_size=64, shuffle=False)
    total, n = 0.0, 0
    with torch.no_grad():
        for b in loader:
            _, info = policy.forward(pre(b))
            total += info["l1_loss"] * len(b["index"])
            n += len(b["index"])
    return total / n


def weights_digest(ckpt: Path) -> str:
    """sha256 of a checkpoint's weights file."""
    h = hashlib.sha256()
    with open(ckpt / "model.safetensors", "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def success(ckpt: Path, a, out: Path) -> dict:
    cmd = [str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", *env_args(a), f"--eval.n_episodes={a.episodes}",
           f"--eval.batch_size={min(10, a.episodes)}", "--policy.device=cpu", f"--output_dir={out}",
           f"--seed={a.seed}"]
    done = out / "eval_info.json"
    # A rerun reuses an evaluation made by the same command on the same weights (a retrained run writes
    # new weights to the same checkpoint paths).
    stamp, key = out / "command.json", {"command": cmd, "weights_sha256": weights_digest(ckpt)}
    if not (done.is_file() and stamp.is_file() and json.loads(stamp.read_text()) == key):
        shutil.rmtree(out, ignore_errors=True)
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        stamp.write_text(json.dumps(key))
    info = json.loads(done.read_text())
    overall = info.get("overall", info.get("aggregated", {}))
    n = int(overall.get("n_episodes", a.episodes))
    k = round(overall["pc_success"] * n / 100)
    lo, hi = wilson(k, n)
    return {"successes": k, "episodes": n, "rate": k / n, "wilson95": [lo, hi]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--env-type", default="maniskill")
    ap.add_argument("--task", default="PickCube-v1")
    ap.add_argument("--robot", default=None)
    ap.add_argument("--demos", type=int, default=None, help="training demonstrations (default: the demo's)")
    ap.add_argument("--steps", type=int, default=None, help="training steps (default: the demo's)")
    ap.add_argument("--every", type=int, default=None, help="checkpoint every N steps (default: steps / 6)")
    ap.add_argument("--episodes", type=int, default=50, help="evaluation episodes per checkpoint")
    ap.add_argument("--seed", type=int, default=first_seed("validation"), help="first evaluation seed")
    ap.add_argument("--val-episodes", type=int, default=20)
    ap.add_argument("--train-args", default="", help="extra lerobot-train options")
    ap.add_argument("--train-dir", type=Path, default=None,
                    help="an existing lerobot-train output dir (e.g. the demo's) to evaluate instead of training; "
                         "its log is read from <train-dir>.log when present")
    ap.add_argument("--out", type=Path, default=REPO / "results" / "learning_curve.json")
    a = ap.parse_args(argv)
    demo = (REPO / "examples" / "demo.sh").read_text()
    # examples/demo.sh sets EPISODES and STEPS in `if [ robosuite ]; then ...; else ...; fi`: the first
    # default of each is robosuite's, the last ManiSkill's.
    eps = re.findall(r"EPISODES=\$\{DEMO_EPISODES:-(\d+)\}", demo) or ["500"]
    pick = 0 if a.env_type == "robosuite" else -1
    demos = a.demos or int(eps[pick])
    steps = a.steps or demo_steps(a.env_type)
    if a.train_dir is not None:  # what that run really used
        if not (a.train_dir / "checkpoints" / "last").exists():
            raise SystemExit(f"{a.train_dir} has no checkpoints/last: pass a lerobot-train --output_dir that finished")
        run_cfg = train_config(a.train_dir)
        steps = int(run_cfg["steps"])
        info = Path(run_cfg["dataset"]["root"]) / "meta" / "info.json"
        demos = json.loads(info.read_text())["total_episodes"] if info.is_file() else demos
    every = a.every or max(1, steps // 6)

    tag = f"{a.env_type}_{a.task}_{a.robot or 'default'}".replace("-", "_")
    work = REPO / "outputs" / "learning_curve" / tag
    data, val = work / "data", work / "val"
    record(a, val, f"local/lc_{tag}_val", a.val_episodes, seed=50000)
    train_dir = a.train_dir or work / "train"
    train_log = train_dir.with_suffix(".log") if a.train_dir else work / "train.log"
    train_s = None  # only measured when this script trains
    if a.train_dir is None and not (train_dir / "checkpoints" / "last").exists():
        record(a, data, f"local/lc_{tag}", demos, seed=0)
        cmd = [str(BIN / "lerobot-train"), *demo_train_args(), *a.train_args.split(), f"--dataset.repo_id=local/lc_{tag}",
               f"--dataset.root={data}", f"--steps={steps}", f"--save_freq={every}", "--log_freq=50",
               "--policy.device=cpu", "--policy.push_to_hub=false", "--wandb.enable=false",
               f"--output_dir={train_dir}", "--job_name=learning_curve"]
        t0 = time.perf_counter()
        # LeRobot logs to stderr: keep both streams, as examples/demo.sh does.
        log = subprocess.run(cmd, check=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True).stdout
        train_s = time.perf_counter() - t0
        train_log.write_text(log)
    log = train_log.read_text() if train_log.exists() else ""
    # LeRobot prints steps rounded ("step:1K"), so number the log windows: one every log_freq steps.
    log_freq = int(train_config(train_dir).get("log_freq", 100))
    train_l1 = [((i + 1) * log_freq, float(m.group(1)))
                for i, m in enumerate(re.finditer(r"step:\S+ .*?l1_loss:([\d.]+)", log))]

    points = []
    for ckpt_dir in sorted((train_dir / "checkpoints").iterdir()):
        if not ckpt_dir.name.isdigit():
            continue
        step = int(ckpt_dir.name)
        ckpt = ckpt_dir / "pretrained_model"
        s = success(ckpt, a, work / f"eval_{step:06d}")
        v = val_l1(ckpt, val, f"local/lc_{tag}_val")
        points.append({"step": step, "success": s, "val_l1": v})
        print(f"step {step:6d}: success {s['successes']}/{s['episodes']} (Wilson {s['wilson95'][0]:.2f}-"
              f"{s['wilson95'][1]:.2f}), val L1 {v:.3f}", flush=True)

    result = {"machine": {"cpu": cpu_model(), "cores": os.cpu_count()},
              "command": " ".join(["benchmarks/learning_curve.py", *(argv or sys.argv[1:])]),
              "env": env_args(a), "train_dir": str(train_dir), "demos": demos, "steps": steps, "train_s": train_s, "train_l1": train_l1,
              "points": points}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(result, indent=2))
    plot(result, a.out.with_suffix(".png"))
    print(f"wrote {a.out} and {a.out.with_suffix('.png')}")
    return 0


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = result["points"]
    steps = [p["step"] for p in pts]
    rate = [100 * p["success"]["rate"] for p in pts]
    lo = [100 * p["success"]["wilson95"][0] for p in pts]
    hi = [100 * p["success"]["wilson95"][1] for p in pts]
    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=110)
    ax.fill_between(steps, lo, hi, alpha=0.2, color="tab:blue")
    ax.plot(steps, rate, "o-", color="tab:blue", label="success (95% Wilson)")
    ax.set_xlabel("training step")
    ax.set_ylabel("success on new episodes (%)", color="tab:blue")
    ax.set_ylim(0, 100)
    ax2 = ax.twinx()
    if result["train_l1"]:
        ts, tl = zip(*result["train_l1"])
        ax2.plot(ts, tl, color="tab:gray", lw=1, label="train L1")
    ax2.plot(steps, [p["val_l1"] for p in pts], "s--", color="tab:red", label="validation L1")
    ax2.set_ylabel("action L1 (normalised)")
    lines = ax.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
    labels = ax.get_legend_handles_labels()[1] + ax2.get_legend_handles_labels()[1]
    ax.legend(lines, labels, loc="center right", fontsize=8)
    ax.set_title(f"icrt_histat learning curve ({' '.join(result['env'][:2])}, {result['demos']} demos)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)


if __name__ == "__main__":
    raise SystemExit(main())
