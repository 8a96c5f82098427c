"""Why a CubeToZone policy fails: at the first gripper-close command of each rollout, which cube is nearest
the TCP (in the horizontal plane) and how far it is.

If the nearest cube is the prompt's cube in most rollouts but a few centimetres away, the prompt was read
and the grasp is imprecise; if the nearest cube is the target about a third of the time (chance with three
cubes) and far from every cube, the policy closes between cubes: it did not read which cube to take.
Validation seeds only (``lerobot_histat.seeds``): this is a tool for choosing, not for reporting.

    python benchmarks/icl_grasp_diagnosis.py --checkpoint CKPT --prompt_root outputs/icl/data/prompts \\
        --column trained --per_pair 2 --out results/icl/grasp_diagnosis.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import torch

from lerobot_histat.envs.families.cube_to_zone import CUBE_TO_ZONE

from lerobot_histat.bench.loading import load_for_eval as load
from lerobot_histat.envs.maniskill import state_block
from lerobot_histat.metrics.prompt_following import family_env_config as env_config, named_cube_to_zone_cm
from lerobot_histat.policies.object_pointer import ObjectPointer, group_members


def watch_pointer(policy) -> list[list[int]] | None:
    """The object pointer's pick per group (last decoder position) at every model call, or None without a
    pointer: whether a failure is a wrong pick (the prompt misread) or a right pick badly acted on."""
    pointer = next((m for m in policy.modules() if isinstance(m, ObjectPointer)), None)
    if pointer is None:
        return None
    picks: list[list[int]] = []
    pointer.register_forward_hook(  # inputs: (h, x[, prompt_logits]), as ICRT.chunks calls it
        lambda mod, inputs, _out: picks.append([int(w.reshape(-1, w.shape[-1])[-1].argmax())
                                                for w in mod.weights(inputs[0], *inputs[2:])]))
    return picks



def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--prompt_root", required=True)
    p.add_argument("--prompt_repo_id", default="local/icl_prompts")
    p.add_argument("--column", choices=("trained", "held_out"), default="trained")
    p.add_argument("--per_pair", type=int, default=2)
    p.add_argument("--oracle", action="store_true", help="the checkpoint reads the pair's one-hots (task_in_state)")
    p.add_argument("--full", action="store_true",
                   help="run each episode to its end: also whether the named cube was lifted, where it ended, success")
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args(argv)
    from lerobot.envs.factory import make_env_pre_post_processors
    from lerobot.envs.utils import preprocess_observation

    policy, pre, post = load(a.checkpoint)
    if policy.config.use_prompt:
        policy.use_prompts(a.prompt_root, repo_id=a.prompt_repo_id)
    picks = watch_pointer(policy)
    pairs = CUBE_TO_ZONE.train if a.column == "trained" else CUBE_TO_ZONE.held_out
    rows = []
    for k, v in enumerate(pairs):
        cfg = dataclasses.replace(env_config(a.oracle), task=v.task, terminate_on_success=False, features={},
                                  features_map={})
        env_pre, env_post = make_env_pre_post_processors(env_cfg=cfg, policy_cfg=policy.config)
        env = cfg.make_single_env(render_mode=None)
        target = CUBE_TO_ZONE.cubes.index(v.cube)
        for seed in CUBE_TO_ZONE.rollout_seeds("validation", a.column != "trained", k, a.per_pair):
            obs, _ = env.reset(seed=seed)
            policy.reset()
            if picks is not None:
                picks.clear()
            row = {"pair": v.task, "seed": seed, "closed_at": None}
            if a.full:
                row.update(success=False, named_cube_max_z_cm=0.0)
            for t in range(cfg.episode_length):
                batch = preprocess_observation({key: val[None] for key, val in obs.items()})
                batch["task"] = [env.task_description]
                with torch.inference_mode():
                    action = post(policy.select_action(pre(env_pre(batch))))
                action = env_post({"action": action})["action"][0].numpy()
                if action[-1] < 0 and row["closed_at"] is None:  # the first close command
                    es = obs["environment_state"]
                    d = [float(np.linalg.norm(state_block(es, v.task, f"tcp_to_{c}_cube")[:2]))
                         for c in CUBE_TO_ZONE.cubes]
                    row.update(closed_at=t, nearest=CUBE_TO_ZONE.cubes[int(np.argmin(d))], target=v.cube,
                               xy_to_target_cm=100 * d[target], xy_to_nearest_cm=100 * min(d))
                    if not a.full:
                        break
                obs, _, term, trunc, info = env.step(action)
                if a.full:
                    z_cm = 100 * float(state_block(obs["environment_state"], v.task, f"{v.cube}_cube_pose")[2])
                    row["named_cube_max_z_cm"] = round(max(row["named_cube_max_z_cm"], z_cm), 2)
                    if bool(info.get("is_success", False)):
                        row["success"] = True
                        break
                    if term or trunc:
                        break
            if a.full:  # where the named cube ended, from the named zone's centre; its height; the gripper
                row["final_named_cube_to_zone_cm"] = named_cube_to_zone_cm(obs["environment_state"], v)
                row["final_named_cube_z_cm"] = round(
                    100 * float(state_block(obs["environment_state"], v.task, f"{v.cube}_cube_pose")[2]), 2)
                row["final_gripper_open"] = bool(action[-1] > 0)
                row["steps"] = t + 1
            if picks:  # per group, the member the pair names (e.g. "red_cube" in "red_cube,green_cube,blue_cube")
                named = (f"{v.cube}_cube", f"{v.zone}_zone")
                for g, group in enumerate(policy.config.object_pointer_groups):
                    members = group_members(group)
                    name = next(m for m in members if m in named)
                    share = np.mean([pick[g] == members.index(name) for pick in picks])
                    row[f"pointer_names_{name.rsplit('_', 1)[1]}"] = round(float(share), 3)
            rows.append(row)
            print(row, flush=True)
        env.close()
    closed = [r for r in rows if r["closed_at"] is not None]
    summary = {"checkpoint": a.checkpoint, "column": a.column, "episodes": len(rows), "closed": len(closed),
               "nearest_is_target": sum(r["nearest"] == r["target"] for r in closed),
               "median_xy_to_target_cm": float(np.median([r["xy_to_target_cm"] for r in closed])) if closed else None,
               "median_xy_to_nearest_cm": float(np.median([r["xy_to_nearest_cm"] for r in closed])) if closed else None,
               "command": " ".join(sys.argv), "rows": rows}
    if a.full:
        summary.update(successes=sum(r["success"] for r in rows),
                       lifted_named_cube=sum(r["named_cube_max_z_cm"] > 4.0 for r in rows))
    if rows and "pointer_names_cube" in rows[0]:  # rollouts whose pointer named the pair in most model calls
        summary.update(pointer_names_cube=sum(r["pointer_names_cube"] > 0.5 for r in rows),
                       pointer_names_zone=sum(r["pointer_names_zone"] > 0.5 for r in rows))
    print(json.dumps({k: v for k, v in summary.items() if k != "rows"}))
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(summary, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
