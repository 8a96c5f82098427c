"""Which cubes does a StackOrder checkpoint's per-step entity pointer pick, stage by stage of the tower?

For an ``icrt_histat`` checkpoint whose entity pointer picks at every step (``--policy.entity_pointer=true
--policy.entity_pointer_per_step=true --policy.entity_pointer_heads=2``, ``STACK_ORDER.entity_pointer_args``),
the picks depend on the rollout's decoder state, so they are read during closed-loop rollouts: a forward
pre-hook on the pointer the rollout runs (``policy.inference_model.pointer``, an ``ObjectPointer``) keeps
the per-pick logits it is given (its third input, ``(B, members)`` per pick), and each step is given the
picks of the latest pointer call (a new chunk, hence a call, every ``n_action_steps`` steps). No policy code
is changed.

The prompt shown is a demonstration of the env's own order (the right prompt; the table's ``right_prompt``
row, same seeds and prompt draws). Each step is scored by the stage of that order the step's observation shows
(the simulator's ``info["on"]`` after the previous step; 0 at the first step; an episode stops once the order
has both stages, so steps are at stage 0 or 1): stage 0 -> the cube to move is the middle one, to stand it on
the bottom one; stage 1 -> the top one, on the middle one.

Reported per column (trained / held-out orders) and per head: the share of steps whose pick is the cube to move
and the share whose pick is the cube to stand it on, by stage, with 95% Wilson intervals and the step counts
(chance 1/3), the mean softmax weight on each; and the share of episodes, of those with steps at both stages,
whose head's most frequent pick differs between the two stages (the pick follows the episode).

    python benchmarks/icl_stack_picks.py --checkpoint outputs/icl_stack/train_icrt/checkpoints/last/pretrained_model \
        --prompt_root outputs/icl_stack/data/prompts --out results/icl_stack/picks.json
    python benchmarks/icl_stack_picks.py ... --seeds test --episodes 30

Writes the JSON (command, machine with the git commit, data fingerprints, per-episode per-step picks, summary)
to ``--out`` and the markdown table to ``<out>.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections import Counter
from dataclasses import dataclass

import torch

from lerobot_histat.bench import prompt_table
from lerobot_histat.bench.loading import load_for_eval
from lerobot_histat.bench.prompt_table import fmt_share
from lerobot_histat.envs.families.stack_order import STACK_ORDER
from lerobot_histat.metrics.rollouts import share
from lerobot_histat.metrics.stage_following import N_STAGES, StageOutcome, run_stage_episodes
from lerobot_histat.metrics.stage_following import family_env_config as env_config
from lerobot_histat.policies.entity_tokens import EntityLayout, alike_groups

COLUMNS = {"trained": STACK_ORDER.train, "held_out": STACK_ORDER.held_out}
#: per stage seen, (the cube to move, the cube to stand it on) as heights of the order
ROLES = (("middle", "bottom"), ("top", "middle"))


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True, help="icrt_histat checkpoint with a per-step entity pointer")
    p.add_argument("--prompt_root", required=True, help="LeRobotDataset of prompt demonstrations of every order")
    p.add_argument("--prompt_repo_id", default="local/stack_prompts")
    p.add_argument("--episodes", type=int, default=10,
                   help="episodes per column (at least; spread evenly over its orders)")
    p.add_argument("--seeds", choices=("validation", "test"), default="validation")
    p.add_argument("--batch_size", type=int, default=10)
    p.add_argument("--out", default="results/icl_stack/picks.json")
    # what prompt_table.result_header / data_fingerprints read of a table's options
    p.set_defaults(bc_checkpoint=None, oracle_checkpoint=None, full_length=False)
    return p.parse_args(argv)


def roles(task: str, stage: int) -> tuple[str, str]:
    """``(cube to move, cube to stand it on)`` of the order ``task`` at ``stage`` (0 or 1)."""
    v = STACK_ORDER.variants[task]
    return tuple(getattr(v, height) for height in ROLES[stage])


def check_per_step(config) -> None:
    """Refuse a checkpoint whose pointer does not pick at every step (nothing per step to read)."""
    if not (getattr(config, "entity_pointer", False) and getattr(config, "entity_pointer_per_step", False)):
        raise SystemExit("this checkpoint has no per-step entity pointer (--policy.entity_pointer=true "
                         "--policy.entity_pointer_per_step=true): there is no pick per step to read; for a "
                         "per-prompt pick use benchmarks/icl_picks.py")


def cube_picks(policy) -> tuple[list[int], list[str]]:
    """The pointer's picks over StackOrder's cubes (one per head, indices into its picks) and the cubes' names
    in member order."""
    check_per_step(policy.config)
    layout = EntityLayout.from_config(policy.config.entity_layout)
    groups = [[layout.entities[j].name for j in g] for g in alike_groups(layout)]
    cubes = [g for g, names in enumerate(groups) if sorted(names) == sorted(STACK_ORDER.cubes)]
    if not cubes:
        raise SystemExit(f"the entity pointer's kinds are {groups}, none of them StackOrder's cubes "
                         f"{list(STACK_ORDER.cubes)}: not a StackOrder checkpoint")
    return [p for p, g in enumerate(policy.inference_model.pick_group) if g == cubes[0]], groups[cubes[0]]


class PickRecorder:
    """While active, per ``select_action`` call (one env step), each pick's argmax ``(B,)`` and softmax weights
    ``(B, members)`` of the latest pointer call: ``steps[t] = (argmaxes, weights)``, lists over the picks.

    A forward pre-hook on ``policy.inference_model.pointer`` (the module ``select_action`` runs) reads the
    logits it is given; ``select_action`` is wrapped on the instance (removed on exit) to mark the steps."""

    def __init__(self, policy):
        self.policy = policy
        self.latest: tuple[list, list] | None = None
        self.steps: list[tuple[list, list]] = []

    def _capture(self, _module, args, kwargs):
        logits = args[2] if len(args) > 2 else kwargs.get("prompt_logits")
        if logits is None or any(lg.ndim != 2 for lg in logits):
            raise RuntimeError("the pointer was not given per-sample logits (B, members) per pick")
        weights = [lg.float().softmax(-1).cpu() for lg in logits]
        self.latest = ([w.argmax(-1) for w in weights], weights)

    def __enter__(self) -> PickRecorder:
        pointer = self.policy.inference_model.pointer
        if pointer is None:
            raise SystemExit("this checkpoint has no pointer to read picks from")
        self._hook = pointer.register_forward_pre_hook(self._capture, with_kwargs=True)
        select_action = self.policy.select_action

        def recorded(batch, **kwargs):
            action = select_action(batch, **kwargs)
            if self.latest is None:
                raise RuntimeError("select_action ran without a pointer call")
            self.steps.append(self.latest)
            return action

        self.policy.select_action = recorded
        return self

    def __exit__(self, *exc) -> None:
        self._hook.remove()
        del self.policy.select_action


@dataclass
class PickEpisode:
    seed: int
    env_task: str
    prompt_task: str
    #: per step run: ``{"stage": the prompt's order's stage the step's observation shows, "picks": the cube
    #: each head picks, "weights": each head's softmax weights over the cubes (the result's ``members`` order)}``
    steps: list[dict]


def episode_picks(outcome: StageOutcome, calls: list, i: int, heads: list[int],
                  members: list[str]) -> PickEpisode:
    """Episode ``i`` of a batch: its stage outcome and the recorder's per-step picks (``calls``)."""
    seen = [0] + [int(s) for s in outcome.stages_per_step[:-1]]  # the stage after the previous step
    steps = [{"stage": stage, "picks": [members[int(calls[t][0][p][i])] for p in heads],
              "weights": [[round(float(w), 4) for w in calls[t][1][p][i]] for p in heads]}
             for t, stage in enumerate(seen)]
    return PickEpisode(outcome.seed, outcome.env_task, outcome.prompt_task, steps)


def _mean(values: list[float]) -> float | None:
    return sum(values) / len(values) if values else None


def summarise(episodes: list[PickEpisode], members: list[str], n_heads: int) -> dict:
    """Per head: per stage, the steps, the share picking the cube to move (``move``) and the cube to stand it
    on (``stand``) with the mean weight on each; and ``changes_with_stage``: of the episodes with steps at both
    stages, those whose most frequent pick differs between them."""
    out: dict = {"episodes": len(episodes), "steps": sum(len(e.steps) for e in episodes)}
    for h in range(n_heads):
        head: dict = {}
        for stage in range(N_STAGES):
            at = [(e, s) for e in episodes for s in e.steps if s["stage"] == stage]
            cell: dict = {"steps": len(at)}
            for what, k in (("move", 0), ("stand", 1)):
                hit, weight = [], []
                for e, s in at:
                    cube = roles(e.prompt_task, stage)[k]
                    hit.append(s["picks"][h] == cube)
                    weight.append(s["weights"][h][members.index(cube)])
                cell[what] = share(sum(hit), len(at))
                cell[f"{what}_weight"] = _mean(weight)
            head[f"stage_{stage}"] = cell
        both = [e for e in episodes if {s["stage"] for s in e.steps} >= set(range(N_STAGES))]
        modal = [[Counter(s["picks"][h] for s in e.steps if s["stage"] == st).most_common(1)[0][0]
                  for st in range(N_STAGES)] for e in both]
        head["changes_with_stage"] = share(sum(len(set(m)) > 1 for m in modal), len(both))
        out[f"head_{h}"] = head
    return out


def measure_column(column: str, a, policy, pre, post, heads: list[int],
                   members: list[str]) -> list[PickEpisode]:
    """The column's episodes, spread over its orders, on the table's seeds, each prompted by its own order."""
    orders = COLUMNS[column]
    per_order = -(-a.episodes // len(orders))
    out = []
    for k, v in enumerate(orders):
        seeds = STACK_ORDER.rollout_seeds(a.seeds, column != "trained", k, per_order)
        for start in range(0, len(seeds), a.batch_size):  # the batches rollout_records would run
            batch = seeds[start:start + a.batch_size]
            with PickRecorder(policy) as rec:
                outcomes = run_stage_episodes(policy, pre, post, env_config(), v.task, batch, v.task,
                                              batch_size=len(batch))
            out += [episode_picks(o, rec.steps, i, heads, members) for i, o in enumerate(outcomes)]
    return out


def markdown(summary: dict, n_heads: int) -> str:
    def weight(x):
        return "-" if x is None else f"{x:.2f}"

    def fmt(r: dict) -> str:  # a share() with its own n
        return fmt_share({"r": r, "n": r["n"]}, "r")

    lines = ["Per-step entity pointer picks on StackOrder, the env's own order as the prompt (chance 1/3)", "",
             "| orders | head | stage | steps | pick = cube to move | weight on it | pick = cube to stand on | "
             "weight on it |", "|---|---|---|---|---|---|---|---|"]
    for col, s in summary.items():
        for h in range(n_heads):
            for stage, (move, stand) in enumerate(ROLES):
                c = s[f"head_{h}"][f"stage_{stage}"]
                lines.append(f"| {col} | {h} | {stage} ({move} on {stand}) | {c['steps']} | {fmt(c['move'])} | "
                             f"{weight(c['move_weight'])} | {fmt(c['stand'])} | {weight(c['stand_weight'])} |")
    lines += ["", "| orders | head | episodes whose most frequent pick differs between stage 0 and 1 |",
              "|---|---|---|"]
    lines += [f"| {col} | {h} | {fmt(s[f'head_{h}']['changes_with_stage'])} |"
              for col, s in summary.items() for h in range(n_heads)]
    return "\n".join(lines)


def load_checked(path: str):
    """``load_for_eval``, refusing a checkpoint without a per-step entity pointer before it is prompted."""
    loaded = load_for_eval(path)
    check_per_step(loaded[0].config)
    return loaded


def main(argv=None) -> int:
    a = parse_args(argv)
    t0 = time.time()
    prompt_ds, by_task = prompt_table.prompt_actions_by_task(a.prompt_repo_id, a.prompt_root,
                                                             lambda text: STACK_ORDER.by_description(text).task)
    missing = [v.task for orders in COLUMNS.values() for v in orders if v.task not in by_task]
    if missing:
        raise SystemExit(f"the prompt dataset {a.prompt_root} has no demonstration of {missing}")
    policy, pre, post = prompt_table.load_models(a, load_checked, prompt_ds)["icrt"]
    heads, members = cube_picks(policy)
    episodes, summary = {}, {}
    for col in COLUMNS:
        episodes[col] = measure_column(col, a, policy, pre, post, heads, members)
        summary[col] = summarise(episodes[col], members, len(heads))
        print(f"{col}: {summary[col]['episodes']} episodes, {summary[col]['steps']} steps", flush=True)
    table = markdown(summary, len(heads))
    print("\n" + table)
    result = {
        **prompt_table.result_header("benchmarks/icl_stack_picks.py", argv, a),
        "split": {"train": STACK_ORDER.train_orders, "held_out": STACK_ORDER.held_out_orders},
        "members": members, "pointer_picks": heads, "chance": 1 / 3,
        "n_action_steps": policy.config.n_action_steps, "seconds": round(time.time() - t0, 1),
        "summary": summary, "markdown": table,
        "episodes": {col: [dataclasses.asdict(e) for e in eps] for col, eps in episodes.items()},
    }
    prompt_table.write_result(a.out, result, table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
