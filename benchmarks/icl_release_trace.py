"""What the gripper does when a StackOrder policy lets go of its first cube: per-step traces around stage 1.

On the general path, stage 1 (the middle cube on the bottom one) stood only briefly in most episodes
(``docs/in_context.md``). This rolls a checkpoint out with the right prompt, runs every episode to full
length, and keeps at every step the executed gripper command, the finger opening, which cube is grasped and
the stages. Per episode that builds stage 1 it reports, around the first step it stands:

* ``max_release_command``: the largest gripper command in the 4 steps before and the 6 after (the expert
  commands +1 to open, so a value well below 1 is a release only part way);
* ``opened_fully``: the fingers opened past the expert's release threshold (6 cm) within 10 steps;
* ``regrasped``: the cube just placed was grasped again within 20 steps;
* ``lost_within_20``: stage 1 no longer stood within 20 steps, and ``standing_at_end``;
* for a loss within 20 steps, how far the TCP rose and travelled in the plane before it
  (``tcp_rise_before_loss``, ``tcp_travel_before_loss``; the expert rises 8-11 cm before it moves on).

    python benchmarks/icl_release_trace.py --checkpoint outputs/icl_stack_general/train/checkpoints/last/pretrained_model \\
        --prompt_root outputs/icl_stack_general/data/prompts --prompt_repo_id local/stack_prompts \\
        --episodes 5 --out results/icl_stack/release_trace_validation.json [--snap_binary_actions]

Validation seeds only (``STACK_ORDER.rollout_seeds('validation', ...)``, the trained orders, the right prompt).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_histat.bench import prompt_table
from lerobot_histat.bench.loading import load_for_eval
from lerobot_histat.envs.families.stack_order import STACK_ORDER
from lerobot_histat.metrics.rollouts import rollout_records, share
from lerobot_histat.metrics.stage_following import family_env_config, track_stages

#: fingers opened at least this far (m, both fingers): the expert's own test before it backs off
OPEN_FINGERS = 0.06
BEFORE, AFTER, OPEN_WITHIN, LOST_WITHIN = 4, 6, 10, 20


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--prompt_root", required=True)
    p.add_argument("--prompt_repo_id", default="local/stack_prompts")
    p.add_argument("--episodes", type=int, default=5, help="episodes per trained order")
    p.add_argument("--batch_size", type=int, default=5)
    p.add_argument("--snap_binary_actions", action="store_true")
    p.add_argument("--out", required=True)
    # what the tables' loader and result header read besides these: no baselines, validation seeds, full length
    p.set_defaults(bc_checkpoint=None, oracle_checkpoint=None, seeds="validation", full_length=True)
    return p.parse_args(argv)


def gripper_index(env) -> int:
    names = list(env.action_names)
    if "gripper" not in names:
        raise SystemExit(f"no action named 'gripper' in {names}: this trace needs the gripper command")
    return names.index("gripper")


def step_record(env, action: np.ndarray, info: dict) -> dict:
    scene = env.unwrapped_ms
    fingers = scene.agent.robot.get_qpos()[0, -2:]
    return {"on": np.asarray(info["on"], dtype=bool).reshape(3, 3).tolist(),
            "gripper": float(action[gripper_index(env)]), "fingers": float(fingers.sum()),
            "tcp": [round(float(x), 4) for x in scene.agent.tcp.pose.p[0]],
            "grasped": [bool(g) for g in scene.lerobot_privileged_state()["cubes_grasped"][0]]}


def around_stage_1(rows: list[dict], stages: str, mover: int) -> dict | None:
    """The release measures of one episode (None: stage 1 never stood)."""
    first = stages.find("1")
    if first < 0:
        first = stages.find("2")
    if first < 0:
        return None
    window = rows[max(0, first - BEFORE):first + AFTER]
    after = stages[first:first + LOST_WITHIN]
    return {
        "first_step": first + 1,
        "max_release_command": round(max(r["gripper"] for r in window), 3),
        "opened_fully": any(r["fingers"] >= OPEN_FINGERS for r in rows[first:first + OPEN_WITHIN]),
        "regrasped": any(r["grasped"][mover] for r in rows[first + 1:first + LOST_WITHIN]),
        "lost_within_20": "0" in after,
        "standing_at_end": stages[-1] != "0",
        **moved_before_loss(rows, first, stages.find("0", first)),
    }


def moved_before_loss(rows: list[dict], first: int, lost: int) -> dict:
    """How the TCP moved from the first step stage 1 stood to the step it was first lost (within
    ``LOST_WITHIN``): its rise and its travel in the plane (m); a lost cube with little rise and some travel
    was dragged off sideways, with the fingers still around it."""
    if lost < 0 or lost - first > LOST_WITHIN or "tcp" not in rows[first]:
        return {}
    a, b = np.asarray(rows[first]["tcp"]), np.asarray(rows[lost]["tcp"])
    return {"lost_after_steps": lost - first, "tcp_rise_before_loss": round(float(b[2] - a[2]), 4),
            "tcp_travel_before_loss": round(float(np.linalg.norm(b[:2] - a[:2])), 4)}


def main(argv=None) -> int:
    a = parse_args(argv)
    t0 = time.time()
    prompt_ds = LeRobotDataset(a.prompt_repo_id, root=a.prompt_root)
    policy, pre, post = prompt_table.load_models(a, load_for_eval, prompt_ds)["icrt"]
    episodes = []
    for k, v in enumerate(STACK_ORDER.train):
        seeds = STACK_ORDER.rollout_seeds("validation", False, k, a.episodes)
        histories = rollout_records(policy, pre, post, family_env_config(), v.task, seeds, record=None,
                                    reached=lambda _r: False, prompt_text=v.description, batch_size=a.batch_size,
                                    full_length=True, record_step=step_record)
        mover = STACK_ORDER.order_indices(v)[1]
        for seed, rows in zip(seeds, histories, strict=True):
            stages = track_stages([r["on"] for r in rows], v.task, v.task, seed).stages_per_step
            episodes.append({"task": v.task, "seed": seed, "stages_per_step": stages,
                             "release": around_stage_1(rows, stages, mover),
                             "gripper": [round(r["gripper"], 3) for r in rows],
                             "fingers": [round(r["fingers"], 4) for r in rows],
                             "mover_grasped": "".join("1" if r["grasped"][mover] else "0" for r in rows)})
        print(f"{v.task}: {sum(e['release'] is not None for e in episodes[-len(seeds):])}/{len(seeds)} built stage 1",
              flush=True)
    built = [e["release"] for e in episodes if e["release"] is not None]
    n = len(built)
    summary = {"episodes": len(episodes), "built_stage_1": n, "n": n,
               "median_max_release_command": _median([b["max_release_command"] for b in built]),
               **{key: share(sum(b[key] for b in built), n)
                  for key in ("opened_fully", "regrasped", "lost_within_20", "standing_at_end")},
               **{f"median_{key}": _median([b[key] for b in built if key in b])
                  for key in ("lost_after_steps", "tcp_rise_before_loss", "tcp_travel_before_loss")}}
    table = markdown(summary, a)
    print("\n" + table)
    result = {**prompt_table.result_header("benchmarks/icl_release_trace.py", argv, a),
              "thresholds": {"open_fingers_m": OPEN_FINGERS, "steps_before": BEFORE, "steps_after": AFTER,
                             "open_within": OPEN_WITHIN, "lost_within": LOST_WITHIN},
              "seconds": round(time.time() - t0, 1), "summary": summary, "episodes": episodes}
    prompt_table.write_result(a.out, result, table)
    return 0


def markdown(s: dict, a) -> str:
    fmt = prompt_table.fmt_share
    return "\n".join([
        f"Release of the first cube ({'gripper snapped' if a.snap_binary_actions else 'gripper as the policy outputs it'}; "
        f"{s['built_stage_1']} of {s['episodes']} episodes built stage 1):",
        "",
        "| measure | episodes |",
        "|---|---|",
        f"| median of the largest gripper command around the release (+1 opens) | {s['median_max_release_command']} |",
        f"| fingers opened past {OPEN_FINGERS * 100:.0f} cm within {OPEN_WITHIN} steps | {fmt(s, 'opened_fully')} |",
        f"| the placed cube grasped again within {LOST_WITHIN} steps | {fmt(s, 'regrasped')} |",
        f"| stage 1 lost within {LOST_WITHIN} steps | {fmt(s, 'lost_within_20')} |",
        f"| stage 1 standing at the end | {fmt(s, 'standing_at_end')} |",
        f"| of the losses within {LOST_WITHIN} steps, median steps after it stood / TCP rise (m) / TCP travel "
        f"in the plane (m) before it | {s['median_lost_after_steps']} / {s['median_tcp_rise_before_loss']} / "
        f"{s['median_tcp_travel_before_loss']} |",
    ])


def _median(values: list) -> float | None:
    return round(float(np.median(values)), 4) if values else None


if __name__ == "__main__":
    sys.exit(main())
