"""The in-context table on StackOrder: does icrt_histat build the tower its prompt shows, on trained and held-out orders?

Rows (each cell: at least ``--episodes`` episodes, spread evenly over the cell's orders, 95% Wilson intervals):
  1. icrt_histat, prompt of the right order          -> stage 1 / stage 2 of the env's order
  2. icrt_histat, prompt of another order            -> followed the prompt (stage 1 / stage 2 of the prompt's
                                                        order) / did the env's order (its stage 1)
     (``other_prompt_independent``: the prompt shows an order of this column, the env is another of the six;
     its own rollout seeds, disjoint from row 1's inside the same range, ``independent_rollout_seeds``, and its
     own prompt draws, so it is evidence independent of row 1; with the split's orders the env's stage-1 pair,
     its middle cube on its bottom one, is never a pair of the prompt's tower, so building the prompt's tower
     does not count as the env's stage 1: tests/test_stage_following.py checks it)
  3. BC-Transformer (use_prompt=false)               -> stage 1 / stage 2 of the env's order (it cannot know it)
  4. oracle: the order's one-hots in the observation -> the same (trained orders; the ceiling)
  5. replaying the prompt's actions open-loop        -> the same (a floor)
Columns: trained orders / held-out orders (``lerobot_histat/envs/families/stack_order.json``). Prompts come
from ``--prompt_root``, demonstrations recorded on seeds no training episode used (other layouts than the
rollouts'), through the policy's public ``use_prompts``. Rollout seeds: the split's ``test`` range (or
``--seeds validation`` while choosing settings), ``STACK_ORDER.rollout_seeds``. Stages are the simulator's
(``info["on"]``), see ``lerobot_histat/metrics/stage_following.py``: every episode is judged by the prompt's
order (the env's for rows without a prompt) and stops once that order has both stages; the env's order is
scored over the same steps. The policy is given the env's own task text (the prompt is picked by
``prompt_task``). Step limit: the family's 200.

``--full_length``: run every episode to the env's step limit (the env never ends it at success), and report,
of the episodes that completed both stages of the judged order at some step, the share still at both stages at
the last step (95% Wilson). Its cells go to ``<work_dir>/<row>_<column>_full_length.json``.

Resumable: each cell's per-episode outcomes go to ``<work_dir>/<row>_<column>.json`` as soon as they are
measured, and a cell whose file exists is not rerun (delete it to measure again); a file measured with other
weights, seeds or episode count is refused, not read back.

    python benchmarks/icl_stack_table.py --checkpoint outputs/icl_stack/train_icrt/checkpoints/last/pretrained_model \
        --bc_checkpoint outputs/icl_stack/train_bc/checkpoints/last/pretrained_model \
        --prompt_root outputs/icl_stack/data/prompts --work_dir outputs/icl_stack/table \
        --out results/icl_stack/table.json
    python benchmarks/icl_stack_table.py ... --rows right_prompt,other_prompt_independent --full_length
    python benchmarks/icl_stack_table.py --prompt_root outputs/icl_stack/data/prompts --rows replay \
        --seeds validation --episodes 10 --work_dir /tmp/stack_replay --out /tmp/stack_replay.json
"""

from __future__ import annotations

import argparse
import logging
import sys

from lerobot_histat.bench import prompt_table
from lerobot_histat.bench.loading import load_for_eval as load
from lerobot_histat.bench.prompt_table import fmt_share
from lerobot_histat.envs.families.stack_order import STACK_ORDER
from lerobot_histat.metrics.rollouts import independent_rollout_seeds, other_variant
from lerobot_histat.metrics.stage_following import (
    StageOutcome,
    replay_stage_prompts,
    run_stage_episodes,
    summarise_stages,
)
from lerobot_histat.metrics.stage_following import family_env_config as env_config

COLUMNS = {"trained": STACK_ORDER.train, "held_out": STACK_ORDER.held_out}
ROWS = {
    "right_prompt": "icrt_histat, prompt of the right order",
    "other_prompt_independent": "icrt_histat, prompt of another order (own seeds and prompt draws)",
    "bc": "BC-Transformer (use_prompt=false)",
    "oracle": "oracle: the order's one-hots in the observation",
    "replay": "replaying the prompt's actions open-loop",
}
#: rows whose rollouts must not share seeds (nor prompt draws) with the paired rows
INDEPENDENT_ROWS = ("other_prompt_independent",)
#: rows of the prompted checkpoint
PROMPTED_ROWS = ("right_prompt", "other_prompt_independent")


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    prompt_table.add_table_arguments(
        p, rows=",".join(ROWS), work_dir="outputs/icl_stack/table", out="results/icl_stack/table.json",
        prompt_help="LeRobotDataset of prompt demonstrations of the orders of the columns measured",
        full_length_help="run every episode to the env's step limit (no stop at the judged order's 2 stages) "
                         "and report, of the episodes that completed both stages, the share still at both at "
                         "the end")
    return p.parse_args(argv)


def seeds_for(column: str, row: str, k: int, n: int, a) -> list[int]:
    """Seeds of the k-th order of a cell: from the split's range, the same for every paired row; an independent
    row's from the same range, disjoint from theirs (``independent_rollout_seeds``)."""
    if row in INDEPENDENT_ROWS:
        return independent_rollout_seeds(a.seeds, column != "trained", k, n)
    return STACK_ORDER.rollout_seeds(a.seeds, column != "trained", k, n)


def env_variant(row: str, v, k: int):
    """The env's order for the k-th order ``v`` of a column: ``v`` itself, or for the other-prompt row another
    of the six (round-robin; the prompt shows ``v``)."""
    if row in INDEPENDENT_ROWS:
        return other_variant(v, list(STACK_ORDER.variants.values()), k)
    return v


def measure_cell(row: str, column: str, a, models: dict, prompt_actions: dict) -> list[StageOutcome]:
    orders = COLUMNS[column]
    per_order = -(-a.episodes // len(orders))
    out: list[StageOutcome] = []
    full = bool(a.full_length)
    for k, v in enumerate(orders):
        seeds = seeds_for(column, row, k, per_order, a)
        if row == "replay":
            out += replay_stage_prompts(env_config(), v.task, seeds, prompt_actions[v.task], v.task,
                                        full_length=full)
        elif row in PROMPTED_ROWS:
            policy, pre, post = models["icrt"]
            # an independent row draws its prompts from its own stream (seeded by its own rollout seeds)
            prompt_seed = seeds[0] if row in INDEPENDENT_ROWS else None
            out += run_stage_episodes(policy, pre, post, env_config(), env_variant(row, v, k).task, seeds, v.task,
                                      a.batch_size, full_length=full, prompt_seed=prompt_seed)
        else:
            policy, pre, post = models[row]
            out += run_stage_episodes(policy, pre, post, env_config(row == "oracle"), v.task, seeds, None,
                                      a.batch_size, full_length=full)
    return out


def prompt_demos(a) -> tuple[object, dict]:
    """The prompt dataset and its actions per order (for the replay row)."""
    return prompt_table.prompt_actions_by_task(a.prompt_repo_id, a.prompt_root,
                                               lambda text: STACK_ORDER.by_description(text).task)


def markdown(cells: dict, a) -> str:
    def stages(s: dict) -> str:
        return f"stage 1 {fmt_share(s, 'stage_1')}, stage 2 {fmt_share(s, 'stage_2')}"

    def stays(s: dict) -> str:
        if "still_done_at_end" not in s:
            return ""
        if not s["still_done_at_end"]["n"]:
            line = f"; both stages at some step 0/{s['n']} (none to stay done)"
        else:
            line = (f"; both stages at some step {s['completed_both']['k']}/{s['n']}, "
                    f"still both at the end {fmt_share(s, 'still_done_at_end')}")
        if "stage_1_standing_at_end" in s:  # a summary from before it was kept lacks it
            line += f"; stage 1 still standing at the end {fmt_share(s, 'stage_1_standing_at_end')}"
        return line

    def cell(row: str, s: dict) -> str:
        if row in INDEPENDENT_ROWS:
            return f"follows the prompt: {stages(s)}; does the env's order: stage 1 {fmt_share(s, 'env_stage_1')}{stays(s)}"
        return stages(s) + stays(s)

    return prompt_table.markdown_table(cells, ROWS, COLUMNS, ("trained orders", "held-out orders"), cell)


def report_line(row: str, col: str, s: dict, outcomes: list) -> str:
    line = (f"{ROWS[row]:<45} {col:<9} judged order: stage 1 {s['stage_1']['k']}/{s['n']}, "
            f"stage 2 {s['stage_2']['k']}/{s['n']}; env's order: stage 1 {s['env_stage_1']['k']}/{s['n']}")
    if "still_done_at_end" in s:
        line += f"; {s['completed_both']['k']} completed both, {s['still_done_at_end']['k']} of them still at the end"
    return line


def main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    # the lambdas look prompt_demos and measure_cell up when called (tests replace them on this module)
    return prompt_table.run_table(
        parse_args(argv), argv, script="benchmarks/icl_stack_table.py", rows=ROWS, columns=COLUMNS,
        prompted_rows=PROMPTED_ROWS, prompt_demos=lambda a: prompt_demos(a),
        measure=lambda *cell: measure_cell(*cell), load=load, outcome_type=StageOutcome,
        summarise=summarise_stages, markdown=markdown, report=report_line,
        split={"train": STACK_ORDER.train_orders, "held_out": STACK_ORDER.held_out_orders})


if __name__ == "__main__":
    sys.exit(main())
