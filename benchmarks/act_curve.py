"""Success against training steps for one ACT-family run: is the budget what holds ACT back?

One ``lerobot-train`` run (LeRobot ACT by default, with ``observation.environment_state`` normalised:
docs/policies.md#act-env) saving a checkpoint every ``--every`` steps, then ``lerobot-eval`` of each chosen
checkpoint on the same ``--episodes`` validation seeds. Resumable: a finished training or evaluation is
reused, so a rerun only does what is missing. Writes per-checkpoint success with its 95% Wilson interval,
the per-episode outcomes, the training L1 from LeRobot's log, the git commit, the data's fingerprint and
the commands relative to the repo.

    python benchmarks/act_curve.py --root outputs/act_data/PickCube-v1 --repo_id local/act_pickcube \
        --steps 10000 --every 2500 --eval_at 5000,7500,10000 --work_dir outputs/act_validation/curve10k \
        --out results/act_validation/curve10k.json
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from lerobot_histat.bench.machine import machine_info  # noqa: E402
from lerobot_histat.datasets.fingerprint import dataset_fingerprint  # noqa: E402
from lerobot_histat.metrics.stats import wilson  # noqa: E402
from lerobot_histat.seeds import first_seed  # noqa: E402
from lerobot_histat.suite.lerobot_cli import read_eval_info  # noqa: E402

BIN = Path(sys.executable).parent
ENV_MAPPING = '{"VISUAL":"MEAN_STD","STATE":"MEAN_STD","ENV":"MEAN_STD","ACTION":"MEAN_STD"}'
_L1 = re.compile(r"step:(\S+) .*?\bl1_loss:([0-9.]+)")


def rel(cmd: list[str]) -> list[str]:
    return [str(a).replace(str(REPO) + "/", "") for a in cmd]


def run(cmd: list[str], log: Path) -> None:
    print("  " + " ".join(rel(cmd)), flush=True)
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", WANDB_MODE="disabled")
    with open(log, "w") as f:
        proc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, cwd=REPO)
    if proc.returncode != 0:
        raise SystemExit(f"failed (rc {proc.returncode}); see {log}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", required=True)
    ap.add_argument("--repo_id", required=True)
    ap.add_argument("--policy", default="act", choices=["act", "act_histat"])
    ap.add_argument("--steps", type=int, default=10000)
    ap.add_argument("--every", type=int, default=2500)
    ap.add_argument("--eval_at", default=None, help="comma-separated steps to evaluate (default: every checkpoint)")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--start_seed", type=int, default=first_seed("validation"))
    ap.add_argument("--train_args", default="--policy.chunk_size=8 --policy.n_action_steps=1 --batch_size=16 "
                    "--policy.dim_model=256 --policy.dim_feedforward=1024 --policy.temporal_ensemble_coeff=0.01 "
                    "--policy.optimizer_lr=0.0001 --seed=1000 --num_workers=2")
    ap.add_argument("--env_args", default="--env.type=maniskill --env.task=PickCube-v1 --env.obs_type=state")
    ap.add_argument("--work_dir", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    train_dir = a.work_dir / "train"
    extra = a.train_args.split()
    if a.policy == "act":
        extra.append(f"--policy.normalization_mapping={ENV_MAPPING}")  # LeRobot ACT needs it: docs/policies.md
    train_cmd = [str(BIN / "lerobot-train"), f"--policy.type={a.policy}", f"--dataset.repo_id={a.repo_id}",
                 f"--dataset.root={a.root}", *extra, "--policy.device=cpu", "--policy.push_to_hub=false",
                 "--wandb.enable=false", f"--steps={a.steps}", f"--save_freq={a.every}", "--log_freq=100",
                 "--env_eval_freq=0", f"--output_dir={train_dir}", "--job_name=act_curve", *a.env_args.split()]
    train_log = Path(str(a.work_dir) + ".train.log")
    a.work_dir.mkdir(parents=True, exist_ok=True)
    steps = ([int(s) for s in a.eval_at.split(",")] if a.eval_at
             else list(range(a.every, a.steps + 1, a.every)))

    def ckpt_of(step: int) -> Path:
        return train_dir / "checkpoints" / f"{step:06d}" / "pretrained_model"

    if not all((ckpt_of(s) / "model.safetensors").is_file() for s in steps):
        if train_dir.exists():
            raise SystemExit(f"{train_dir} holds an unfinished training without the checkpoints {steps}; remove it "
                             "to train again")
        run(train_cmd, train_log)
    # ACT's optimizer has no schedule, so a run stopped early has the checkpoints a full one would have.
    present = sorted(int(p.name) for p in (train_dir / "checkpoints").iterdir() if p.name.isdigit())
    # LeRobot's log rounds the step ("2K" for 2000-2499), so the windows are kept in order, every 100 steps.
    l1 = [[m.group(1), float(m.group(2))] for m in _L1.finditer(train_log.read_text() if train_log.is_file() else "")]
    points = []
    for step in steps:
        ckpt = ckpt_of(step)
        eval_dir = a.work_dir / f"eval_{step:06d}"
        eval_cmd = [str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", "--policy.device=cpu", *a.env_args.split(),
                    f"--eval.n_episodes={a.episodes}", "--eval.batch_size=10", f"--seed={a.start_seed}",
                    f"--output_dir={eval_dir}"]
        if not (eval_dir / "eval_info.json").is_file():
            run(eval_cmd, Path(str(eval_dir) + ".log"))
        r = read_eval_info(eval_dir)
        lo, hi = wilson(r.successes, r.episodes)
        points.append({"step": step, "successes": r.successes, "episodes": r.episodes, "wilson95": [lo, hi],
                       "per_episode_success": list(r.per_episode_success),
                       "seeds": list(range(a.start_seed, a.start_seed + r.episodes)),
                       "eval_command": rel(eval_cmd)})
        print(f"step {step}: {r.successes}/{r.episodes} ({100 * lo:.0f}-{100 * hi:.0f}%)", flush=True)
    result = {"command": " ".join(["python benchmarks/act_curve.py", *rel(sys.argv[1:] if argv is None else argv)]),
              "machine": machine_info(), "data": {"root": a.root, **dataset_fingerprint(a.root)},
              "train_command": rel(train_cmd), "checkpoints_present": present, "training_l1_log_windows": l1, "points": points}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(result, indent=1))
    lines = ["| steps | success | 95% Wilson |", "|---|---|---|"]
    lines += [f"| {p['step']} | {p['successes']}/{p['episodes']} = {100 * p['successes'] / p['episodes']:.0f}% | "
              f"{100 * p['wilson95'][0]:.0f}-{100 * p['wilson95'][1]:.0f}% |" for p in points]
    md = f"Command: `{result['command']}`; machine {result['machine']['cpu']}, git {result['machine']['git'][:7]}.\n\n"
    a.out.with_suffix(".md").write_text(md + "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
