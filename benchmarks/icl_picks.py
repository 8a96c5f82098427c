"""Which objects does a CubeToZone checkpoint's pointer pick from each prompt demonstration?

For an ``icrt_histat`` checkpoint whose pointer picks from the prompt (the entity pointer,
``--policy.entity_pointer=true``, or the declared pointer with ``--policy.object_pointer_source=prompt``), the
pick depends on the prompt alone, so it can be read without a simulator: every demonstration of the prompt
dataset is encoded as the policy reads a prompt, and the pick per group is compared with the cube and the zone
the demonstration's task names. The task text is used here only to score the picks; the policy never reads it.

    python benchmarks/icl_picks.py --checkpoint outputs/icl_entity_pointer/train/checkpoints/last/pretrained_model \
        --prompt_root outputs/icl_general/data/prompts --out results/icl/entity_pointer_picks.json

Prints, per pair (trained and held-out), how often the cube group's pick is the named cube and the zone
group's the named zone, with the mean softmax weight on them; writes the per-demonstration picks as JSON.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

from lerobot_histat.bench.loading import load_for_eval
from lerobot_histat.envs.families.cube_to_zone import CUBE_TO_ZONE
from lerobot_histat.policies.entity_tokens import EntityLayout, alike_groups
from lerobot_histat.policies.icrt_histat.prompts import split_prompt
from lerobot_histat.suite.provenance import git_state


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--prompt_root", required=True)
    p.add_argument("--prompt_repo_id", default="local/icl_prompts")
    p.add_argument("--out", default="results/icl/picks.json")
    return p.parse_args(argv)


def group_names(policy) -> list[list[str]]:
    """Per pick (a pointer group, or each head of an entity pointer's group), its members' entity names
    (``red``, ...)."""
    cfg = policy.config
    if cfg.entity_pointer:
        if cfg.entity_pointer_per_step:
            raise SystemExit("this checkpoint's entity pointer picks at every step (entity_pointer_per_step), from "
                             "the rollout's decoder state: there is no per-prompt pick to read without a simulator")
        layout = EntityLayout.from_config(cfg.entity_layout)
        names = [[layout.entities[j].name for j in g] for g in alike_groups(layout)]
        return [names[g] for g in policy.model.pick_group]
    if cfg.object_pointer_groups and cfg.object_pointer_source == "prompt":
        return [[m.split("_")[0] for m in g.replace(" ", ",").split(",") if m] for g in cfg.object_pointer_groups]
    raise SystemExit("this checkpoint's picks do not come from the prompt (no entity pointer, no declared pointer "
                     "with object_pointer_source=prompt): nothing to read without a simulator")


def main(argv=None) -> int:
    a = parse_args(argv)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    t0 = time.time()
    policy, _, _ = load_for_eval(a.checkpoint)
    groups = group_names(policy)
    prompt_ds = LeRobotDataset(a.prompt_repo_id, root=a.prompt_root)
    lib = policy.use_prompts(prompt_ds, episodes=list(range(prompt_ds.meta.total_episodes)))
    batch = lib.batch("cpu")
    prompt = {k: v for k, v in split_prompt(batch).items() if isinstance(v, torch.Tensor)}
    with torch.no_grad():
        _, _, _, readout = policy.inference_model.prompt_tokens(prompt, with_losses=False)
    if readout.pointer_logits is None:
        raise SystemExit("the checkpoint gave no pointer logits for its prompts")
    trained = {v.task for v in CUBE_TO_ZONE.train}
    rows = []
    for i, text in enumerate(batch["prompt.task"]):
        v = CUBE_TO_ZONE.by_description(text)
        row = {"row": i, "task": v.task, "held_out": v.task not in trained}
        for names, logits in zip(groups, readout.pointer_logits, strict=True):
            w = logits[i].softmax(-1)
            named = v.cube if v.cube in names else v.zone if v.zone in names else None
            if named is None:
                continue
            what = "cube" if named == v.cube else "zone"
            row[f"{what}_pick"] = names[int(w.argmax())]
            row[f"{what}_right"] = names[int(w.argmax())] == named
            row[f"{what}_weight"] = float(w[names.index(named)])
        rows.append(row)
    summary = {}
    for col, held in (("trained", False), ("held_out", True)):
        sel = [r for r in rows if r["held_out"] == held]
        summary[col] = {"demonstrations": len(sel)}
        for what in ("cube", "zone"):
            if sel and f"{what}_right" in sel[0]:
                summary[col][f"{what}_right"] = sum(r[f"{what}_right"] for r in sel)
                summary[col][f"{what}_weight"] = sum(r[f"{what}_weight"] for r in sel) / len(sel)
    out = {"checkpoint": a.checkpoint, "prompt_root": a.prompt_root, "groups": groups, "chance": 1 / 3,
           "command": "python benchmarks/icl_picks.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "git": git_state(), "machine": platform.node(), "seconds": round(time.time() - t0, 1),
           "summary": summary, "demonstrations": rows}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))
    print("| pairs | demonstrations | pick = named cube | weight on it | pick = named zone | weight on it |")
    print("|---|---|---|---|---|---|")
    for col, s in summary.items():
        n = s["demonstrations"]
        print(f"| {col} | {n} | {s.get('cube_right', '-')}/{n} | {s.get('cube_weight', float('nan')):.2f} | "
              f"{s.get('zone_right', '-')}/{n} | {s.get('zone_weight', float('nan')):.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
