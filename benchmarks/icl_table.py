"""The in-context table on CubeToZone: does icrt_histat do the task its prompt shows, on trained and held-out pairs?

Rows (each cell: at least ``--episodes`` episodes, spread evenly over the cell's pairs, 95% Wilson intervals):
  1. icrt_histat, prompt of the right pair          -> did the env's task
  2. icrt_histat, prompt of another pair            -> followed the prompt / did the env's task
     (``other_prompt``: paired with row 1, the same rollout seeds and the same prompt draws, only the env's
     pair differs; ``other_prompt_independent``: its own rollout seeds, disjoint from row 1's inside the same
     range, ``independent_rollout_seeds``, and its own prompt draws, so it is evidence independent of row 1)
  3. BC-Transformer (use_prompt=false)              -> did the env's task (it cannot know the pair)
  4. oracle: the pair's one-hots in the observation -> did the env's task (trained pairs; the ceiling)
  5. replaying the prompt's actions open-loop       -> did the env's task (a floor)
Columns: trained pairs / held-out pairs (``lerobot_histat/envs/families/cube_to_zone.json``). Prompts come
from ``--prompt_root``, demonstrations recorded on seeds no training episode used (other layouts than the
rollouts'), through the policy's public ``use_prompts``. Rollout seeds: the split's ``test`` range (or
``--seeds validation`` while choosing settings). Success is the simulator's (``info["placed"]``), see
``lerobot_histat/metrics/prompt_following.py``: every row is judged by the FIRST pair placed (prompt's pair vs
env's pair), and the policy is given the env's own task text (the prompt is picked by ``prompt_task``).

``--full_length``: run every episode to the env's step limit (the env never ends it at success), not just to
the first placement; each episode also records whether the prompt's pair (the env's for rows without a
prompt) was placed at any step, the first step, and whether it is still placed at the last step, and each
cell reports, of the episodes that placed it, the share still placed at the end (95% Wilson). Its cells go to
``<work_dir>/<row>_<column>_full_length.json``, apart from the stop-at-first-placement ones.

Resumable: each cell's outcomes go to ``<work_dir>/<row>_<column>.json`` as soon as they are measured, and a
cell whose file exists is not rerun (delete it to measure again).

    python benchmarks/icl_table.py --checkpoint outputs/icl/train_icrt/checkpoints/last/pretrained_model \
        --prompt_root outputs/icl/data/prompts --work_dir outputs/icl/table --out results/icl/table.json
    python benchmarks/icl_table.py ... --rows right_prompt,other_prompt_independent --full_length
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from lerobot_histat.bench.machine import machine_info
from lerobot_histat.datasets.fingerprint import dataset_fingerprint

from lerobot_histat.bench.loading import load_for_eval as load
from lerobot_histat.metrics.prompt_following import family_env_config as env_config
from lerobot_histat.envs.families.cube_to_zone import CUBE_TO_ZONE
from lerobot_histat.metrics.prompt_following import (
    EpisodeOutcome,
    independent_rollout_seeds,
    other_pair,
    replay_prompts,
    run_prompted_episodes,
    summarise,
)

COLUMNS = {"trained": CUBE_TO_ZONE.train, "held_out": CUBE_TO_ZONE.held_out}
ROWS = {
    "right_prompt": "icrt_histat, prompt of the right pair",
    "other_prompt": "icrt_histat, prompt of another pair",
    "other_prompt_independent": "icrt_histat, prompt of another pair (own seeds and prompt draws)",
    "bc": "BC-Transformer (use_prompt=false)",
    "oracle": "oracle: the pair's id in the observation",
    "replay": "replaying the prompt's actions open-loop",
}


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", help="icrt_histat checkpoint (pretrained_model folder)")
    p.add_argument("--bc_checkpoint", help="icrt_histat checkpoint trained with --policy.use_prompt=false")
    p.add_argument("--oracle_checkpoint", help="checkpoint trained on data recorded with --env.task_in_state=true")
    p.add_argument("--prompt_root", required=True, help="LeRobotDataset of prompt demonstrations of all 9 pairs")
    p.add_argument("--prompt_repo_id", default="local/icl_prompts")
    p.add_argument("--rows", default="right_prompt,other_prompt,bc,oracle,replay")
    p.add_argument("--columns", default="trained,held_out",
                   help="which columns to measure now (two processes can share a --work_dir, one column each)")
    p.add_argument("--episodes", type=int, default=50, help="episodes per cell (at least)")
    p.add_argument("--seeds", choices=("test", "validation"), default="test")
    p.add_argument("--batch_size", type=int, default=10)
    p.add_argument("--full_length", action="store_true",
                   help="run every episode to the env's full length (no stop at the first placement) and report, "
                        "of the episodes that placed the prompt's pair, the share still placed at the end")
    p.add_argument("--work_dir", default="outputs/icl/table")
    p.add_argument("--out", default="results/icl/table.json")
    return p.parse_args(argv)


#: rows whose rollouts must not share seeds (nor prompt draws) with the paired rows
INDEPENDENT_ROWS = ("other_prompt_independent",)
#: rows of the prompted checkpoint
PROMPTED_ROWS = ("right_prompt", "other_prompt", "other_prompt_independent")


def seeds_for(column: str, row: str, k: int, n: int, a) -> list[int]:
    """Seeds of the k-th pair of a cell: from the split's range, the same for every paired row; an independent
    row's from the same range, disjoint from theirs (``independent_rollout_seeds``)."""
    if row in INDEPENDENT_ROWS:
        return independent_rollout_seeds(a.seeds, column != "trained", k, n)
    return CUBE_TO_ZONE.rollout_seeds(a.seeds, column != "trained", k, n)


def cell_path(work: Path, row: str, column: str, full_length: bool) -> Path:
    """Where a cell's outcomes are kept (full-length cells apart, so neither resumes from the other)."""
    return work / f"{row}_{column}{'_full_length' if full_length else ''}.json"


def measure_cell(row: str, column: str, a, models: dict, prompt_actions: dict) -> list[EpisodeOutcome]:
    pairs = COLUMNS[column]
    per_pair = -(-a.episodes // len(pairs))
    out: list[EpisodeOutcome] = []
    full = bool(getattr(a, "full_length", False))
    for k, v in enumerate(pairs):
        seeds = seeds_for(column, row, k, per_pair, a)
        if row == "replay":
            out += replay_prompts(env_config(), v.task, seeds, prompt_actions[v.task], v.task, full_length=full)
            continue
        if row in PROMPTED_ROWS:
            policy, pre, post = models["icrt"]
            # other_prompt*: the prompt shows a pair of this column, the env is another pair (any of the nine)
            env_v = v if row == "right_prompt" else other_pair(v, list(CUBE_TO_ZONE.variants.values()), k)
            # an independent row draws its prompts from its own stream (seeded by its own rollout seeds)
            prompt_seed = seeds[0] if row in INDEPENDENT_ROWS else None
            out += run_prompted_episodes(policy, pre, post, env_config(), env_v.task, seeds, v.task, a.batch_size,
                                         full_length=full, prompt_seed=prompt_seed)
        else:
            policy, pre, post = models[row]
            out += run_prompted_episodes(policy, pre, post, env_config(row == "oracle"), v.task, seeds, None,
                                         a.batch_size, full_length=full)
    return out


def prompt_demos(a) -> tuple[object, dict]:
    """The prompt dataset and its actions per task (for the replay row)."""
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(a.prompt_repo_id, root=a.prompt_root)
    eps = ds.meta.episodes.with_format("numpy")
    actions = np.asarray(ds.hf_dataset.with_format("numpy")["action"], dtype=np.float32)
    by_task: dict[str, list] = {}
    for tasks, start, end in zip(eps["tasks"], eps["dataset_from_index"], eps["dataset_to_index"], strict=True):
        by_task.setdefault(CUBE_TO_ZONE.by_description(str(tasks[0])).task, []).append(actions[start:end])
    return ds, by_task


def markdown(cells: dict, a) -> str:
    def fmt(s: dict, key: str) -> str:
        r = s[key]
        n = r.get("n", s["n"])
        return f"{r['k']}/{n} = {100 * r['rate']:.0f}% ({100 * r['ci95'][0]:.0f}-{100 * r['ci95'][1]:.0f}%)"

    def stays(s: dict) -> str:
        if "still_done_at_end" not in s:
            return ""
        if not s["still_done_at_end"]["n"]:
            return f"; placed the prompt's pair at some step 0/{s['n']} (none to stay done)"
        return (f"; placed the prompt's pair at some step {s['completed_prompt_task']['k']}/{s['n']}, "
                f"still placed at the end {fmt(s, 'still_done_at_end')}")

    lines = ["| row | trained pairs | held-out pairs |", "|---|---|---|"]
    for row, label in ROWS.items():
        vals = []
        for col in COLUMNS:
            s = cells.get(f"{row}_{col}")
            if s is None:
                vals.append("not run")
            elif row.startswith("other_prompt"):
                vals.append(f"follows the prompt {fmt(s, 'followed_prompt')}; does the env's task "
                            f"{fmt(s, 'did_env_task')}{stays(s)}")
            else:
                vals.append(fmt(s, "did_env_task") + stays(s))
        lines.append(f"| {label} | {vals[0]} | {vals[1]} |")
    return "\n".join(lines)


def data_fingerprints(a) -> dict:
    """Fingerprints of the prompt dataset and of each checkpoint's training dataset (from its
    ``train_config.json``), so that a later analysis knows which data a figure came from."""
    roots = {"prompts": a.prompt_root}
    for name, ckpt in (("icrt", a.checkpoint), ("bc", a.bc_checkpoint), ("oracle", a.oracle_checkpoint)):
        cfg = Path(ckpt or "") / "train_config.json"
        if ckpt and cfg.is_file():
            roots[f"{name}_training"] = (json.loads(cfg.read_text()).get("dataset") or {}).get("root")
    out = {}
    for name, root in roots.items():
        try:
            out[name] = {"root": root, **dataset_fingerprint(root)} if root else None
        except FileNotFoundError as e:
            out[name] = {"root": root, "error": str(e)}
    return out


def main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    a = parse_args(argv)
    work = Path(a.work_dir)
    work.mkdir(parents=True, exist_ok=True)
    rows = [r.strip() for r in a.rows.split(",") if r.strip()]
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        raise SystemExit(f"unknown rows {unknown}; choose from {list(ROWS)}")
    need = {**{r: "checkpoint" for r in PROMPTED_ROWS}, "bc": "bc_checkpoint", "oracle": "oracle_checkpoint"}
    rows = [r for r in rows if r not in need or getattr(a, need[r])]
    prompt_ds, prompt_actions = prompt_demos(a)
    models: dict = {}
    if a.checkpoint:
        models["icrt"] = load(a.checkpoint)
        # every prompt demonstration of every pair (other layouts than any rollout's), one drawn per env
        models["icrt"][0].use_prompts(prompt_ds, episodes=list(range(prompt_ds.meta.total_episodes)))
        models["icrt"][0].config.prompt_sampling = "random"
    if a.bc_checkpoint:
        models["bc"] = load(a.bc_checkpoint)
    if a.oracle_checkpoint:
        models["oracle"] = load(a.oracle_checkpoint)
    cells, timing = {}, {}
    measure_now = [c.strip() for c in a.columns.split(",") if c.strip()]
    for row in rows:
        for col in COLUMNS:
            if row == "oracle" and col == "held_out":
                continue  # the oracle never saw a held-out pair's id
            path = cell_path(work, row, col, a.full_length)
            if not path.exists() and col not in measure_now:
                continue
            if path.exists():
                outcomes = [EpisodeOutcome(**o) for o in json.loads(path.read_text())["episodes"]]
            else:
                t0 = time.perf_counter()
                outcomes = measure_cell(row, col, a, models, prompt_actions)
                timing[f"{row}_{col}"] = time.perf_counter() - t0
                path.write_text(json.dumps({"episodes": [o.__dict__ for o in outcomes],
                                            "seconds": timing[f"{row}_{col}"], "full_length": a.full_length,
                                            "seeds": a.seeds}, indent=0))
            cells[f"{row}_{col}"] = s = summarise(outcomes)
            line = (f"{ROWS[row]:<45} {col:<9} {s['did_env_task']['k']}/{len(outcomes)} did the env's task, "
                    f"{s['followed_prompt']['k']} followed the prompt")
            if "still_done_at_end" in s:
                line += (f", {s['completed_prompt_task']['k']} placed the prompt's pair, "
                         f"{s['still_done_at_end']['k']} of them still at the end")
            print(line, flush=True)
    table = markdown(cells, a)
    print("\n" + table)
    result = {
        "command": "python benchmarks/icl_table.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "machine": machine_info(),  # with the git commit
        "data": data_fingerprints(a),
        "seeds": a.seeds, "full_length": a.full_length,
        "split": {"train": CUBE_TO_ZONE.train_pairs, "held_out": CUBE_TO_ZONE.held_out_pairs},
        "checkpoints": {"icrt": a.checkpoint, "bc": a.bc_checkpoint, "oracle": a.oracle_checkpoint},
        "prompt_root": a.prompt_root, "cells": cells, "seconds_measured_now": timing, "markdown": table,
    }
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    out.with_suffix(".md").write_text(table + "\n")
    print(f"\nwrote {out} and {out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
