"""Collect issue 42's validation runs (benchmarks/act_validation/run_all.sh) into results/act_validation/:
summary.json, summary.md, and per run its train log, eval log and eval_info.json. Unfinished runs are listed
with their log path."""
from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
from lerobot_histat.compat import train_log_windows  # noqa: E402
from lerobot_histat.metrics.stats import wilson  # noqa: E402
from lerobot_histat.suite.lerobot_cli import read_eval_info  # noqa: E402

W, R = REPO / "outputs/act_validation", REPO / "results/act_validation"
RUNS = [  # (id, work dir, run name, label, what it checks)
    ("act_env", "fixed", "act_lr0.0001", "LeRobot ACT + ENV in normalization_mapping", "the fix (LeRobot ACT)"),
    ("act_histat_env", "fixed", "act_histat_lr0.0001", "act_histat (HiST-AT), new default mapping (ENV)",
     "the fix (act_histat)"),
    ("act_as_shipped", "as_shipped", "act_lr0.0001", "LeRobot ACT as shipped (no ENV entry: env state raw)",
     "cause 1"),
    ("act_env_lr1e-5", "fixed", "act_lr1e-05", "LeRobot ACT + ENV, lr 1e-5 (ACT's preset)", "cause 2"),
    ("act_env_chunk30", "chunk30", "act_lr0.0001", "LeRobot ACT + ENV, chunk 30", "cause 3"),
    ("act_histat_lr3e-4", "fixed", "act_histat_lr0.0003", "act_histat (HiST-AT), lr 3e-4", "variation"),
]
_L1 = re.compile(r"step:(\d+\S*) .*?\bl1_loss:([0-9.]+)")


def rel(cmd: list[str]) -> list[str]:
    return [a.replace(str(REPO) + "/", "") for a in cmd]


def main() -> None:
    R.mkdir(parents=True, exist_ok=True)
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--", "lerobot_histat", "benchmarks"], cwd=REPO,
                           capture_output=True, text=True).stdout.strip() != ""
    start = R / "git_head_at_start.txt"  # HEAD when run_all.sh started (its working tree had the changes)
    out = {"issue": 42, "git_head": head, "working_tree_dirty": dirty,
           "git_head_when_runs_started": start.read_text().strip() if start.is_file() else None,
           "dataset": "outputs/act_data/PickCube-v1 (local/act_pickcube): 800 scripted-expert PickCube-v1 demos, "
                      "seeds from 0 (demonstrations range), 25599 frames, 32.0 frames per episode",
           "record_command": "lerobot-histat-record --env.type=maniskill --env.task=PickCube-v1 --env.obs_type=state "
                             "--num_episodes=800 --root=outputs/act_data/PickCube-v1 --repo_id=local/act_pickcube "
                             "--seed=0 --num_workers=1",
           "driver": "benchmarks/act_validation/run_all.sh (benchmarks/policy_compare.py, one run at a time)",
           "budget": "2500 steps x batch 16, training seed 1000, dim_model 256, dim_feedforward 1024, n_action_steps 1, "
                     "temporal_ensemble_coeff 0.01; 50 episodes on validation seeds 100000-100049",
           "machine_note": "2 shared CPU cores; other workers' jobs ran beside these (load average 3-15), so "
                           "wall times are upper bounds", "runs": []}
    for rid, wd, name, label, checks in RUNS:
        d = W / wd / name
        rec = {"id": rid, "label": label, "checks": checks, "train_log": str((d / "train.log").relative_to(REPO))}
        run = json.loads((d / "run.json").read_text()) if (d / "run.json").is_file() else None
        if run:
            rec["train_command"] = rel(run["train_cmd"])
            rec["eval_command"] = rel(run["eval_cmd"])
            rec["train_wall_s"] = run.get("train_s")
            rec["train_sec_per_step_updt_plus_data"] = run.get("train_sec_per_step")
        text = (d / "train.log").read_text(errors="replace") if (d / "train.log").is_file() else ""
        l1 = [(s, float(v)) for s, v in _L1.findall(text)]
        if l1:
            rec["final_l1"], rec["final_l1_step"] = l1[-1][1], l1[-1][0]
        wins = train_log_windows(text)
        if wins:
            rec["last_step_logged"] = wins[-1]["step"]
        info = d / "eval" / "eval_info.json"
        if run and run.get("successes") is not None and info.is_file():
            ev = read_eval_info(d / "eval")
            lo, hi = wilson(ev.successes, ev.episodes)
            seeds = run["seeds"]
            rec.update(successes=ev.successes, episodes=ev.episodes, wilson_95=[round(lo, 4), round(hi, 4)],
                       eval_wall_s=run.get("eval_s"),
                       per_episode=[{"seed": s, "success": ok} for s, ok in zip(seeds, ev.per_episode_success)])
            dst = R / rid
            dst.mkdir(exist_ok=True)
            shutil.copy(info, dst / "eval_info.json")
            shutil.copy(d / "train.log", dst / "train.log")
            if (d / "eval.log").is_file():
                shutil.copy(d / "eval.log", dst / "eval.log")
            (dst / "commands.txt").write_text("\n".join(" ".join(c) for c in (rec["train_command"], rec["eval_command"])) + "\n")
            rec["status"] = "finished"
        else:
            rec["status"] = ("trained, evaluating" if run and run.get("trained_utc") else "training") if text \
                else "not started"
        out["runs"].append(rec)
    (R / "summary.json").write_text(json.dumps(out, indent=2) + "\n")
    lines = ["# Issue 42: ACT on PickCube, validation seeds", "",
             f"Runs started on git HEAD `{out['git_head_when_runs_started']}` with the issue-42 changes uncommitted "
             f"(since committed; HEAD now `{head}`). "
             f"{out['dataset']}. Budget: {out['budget']}. {out['machine_note']}.", "",
             "| run | checks | success | 95% Wilson | final L1 | train wall | s/step (updt+data) |",
             "|---|---|---|---|---|---|---|"]
    for r in out["runs"]:
        if r["status"] == "finished":
            lo, hi = r["wilson_95"]
            lines.append(f"| {r['label']} | {r['checks']} | {r['successes']}/{r['episodes']} = "
                         f"{100 * r['successes'] / r['episodes']:.0f}% | {100 * lo:.0f}-{100 * hi:.0f}% | "
                         f"{r.get('final_l1', float('nan')):.3f} | {r['train_wall_s']:.0f} s | "
                         f"{r.get('train_sec_per_step_updt_plus_data') or float('nan'):.3f} |")
        elif r["status"] == "trained, evaluating":
            lines.append(f"| {r['label']} | {r['checks']} | evaluating (log `{r['train_log'].replace('train.log', 'eval.log')}`) | | "
                         f"{r.get('final_l1', float('nan')):.3f} | {r['train_wall_s']:.0f} s | "
                         f"{r.get('train_sec_per_step_updt_plus_data') or float('nan'):.3f} |")
        else:
            lines.append(f"| {r['label']} | {r['checks']} | {r['status']} (log `{r['train_log']}`) | | | | |")
    lines += ["", "Commands (relative to the repo; each run's `commands.txt`, logs and `eval_info.json` are in "
              "its folder here):", ""]
    for r in out["runs"]:
        if "train_command" in r:
            lines += [f"- {r['id']}:", "  ```", "  " + " ".join(r["train_command"]), "  " + " ".join(r["eval_command"]),
                      "  ```"]
    (R / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:12 + len(out["runs"])]))


if __name__ == "__main__":
    main()
