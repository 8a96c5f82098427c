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
cell whose file exists is not rerun (delete it to measure again); a file measured with other weights, seeds or
episode count is refused, not read back.

    python benchmarks/icl_table.py --checkpoint outputs/icl/train_icrt/checkpoints/last/pretrained_model \
        --prompt_root outputs/icl/data/prompts --work_dir outputs/icl/table --out results/icl/table.json
    python benchmarks/icl_table.py ... --rows right_prompt,other_prompt_independent --full_length
"""

from __future__ import annotations

import argparse
import logging
import sys

from lerobot_histat.bench import prompt_table
from lerobot_histat.bench.loading import load_for_eval as load
from lerobot_histat.bench.prompt_table import fmt_share
from lerobot_histat.envs.families.cube_to_zone import CUBE_TO_ZONE
from lerobot_histat.metrics.prompt_following import (
    EpisodeOutcome,
    independent_rollout_seeds,
    other_pair,
    replay_prompts,
    run_prompted_episodes,
    summarise,
)
from lerobot_histat.metrics.prompt_following import family_env_config as env_config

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
    prompt_table.add_table_arguments(
        p, rows="right_prompt,other_prompt,bc,oracle,replay", work_dir="outputs/icl/table",
        out="results/icl/table.json", prompt_help="LeRobotDataset of prompt demonstrations of all 9 pairs",
        full_length_help="run every episode to the env's full length (no stop at the first placement) and "
                         "report, of the episodes that placed the prompt's pair, the share still placed at the end")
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
    return prompt_table.prompt_actions_by_task(a.prompt_repo_id, a.prompt_root,
                                               lambda text: CUBE_TO_ZONE.by_description(text).task)


def markdown(cells: dict, a) -> str:
    def stays(s: dict) -> str:
        if "still_done_at_end" not in s:
            return ""
        if not s["still_done_at_end"]["n"]:
            return f"; placed the prompt's pair at some step 0/{s['n']} (none to stay done)"
        return (f"; placed the prompt's pair at some step {s['completed_prompt_task']['k']}/{s['n']}, "
                f"still placed at the end {fmt_share(s, 'still_done_at_end')}")

    def cell(row: str, s: dict) -> str:
        if row.startswith("other_prompt"):
            return (f"follows the prompt {fmt_share(s, 'followed_prompt')}; does the env's task "
                    f"{fmt_share(s, 'did_env_task')}{stays(s)}")
        return fmt_share(s, "did_env_task") + stays(s)

    return prompt_table.markdown_table(cells, ROWS, COLUMNS, ("trained pairs", "held-out pairs"), cell)


def report_line(row: str, col: str, s: dict, outcomes: list) -> str:
    line = (f"{ROWS[row]:<45} {col:<9} {s['did_env_task']['k']}/{len(outcomes)} did the env's task, "
            f"{s['followed_prompt']['k']} followed the prompt")
    if "still_done_at_end" in s:
        line += (f", {s['completed_prompt_task']['k']} placed the prompt's pair, "
                 f"{s['still_done_at_end']['k']} of them still at the end")
    return line


def main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    # the lambdas look prompt_demos and measure_cell up when called (tests replace them on this module)
    return prompt_table.run_table(
        parse_args(argv), argv, script="benchmarks/icl_table.py", rows=ROWS, columns=COLUMNS,
        prompted_rows=PROMPTED_ROWS, prompt_demos=lambda a: prompt_demos(a),
        measure=lambda *cell: measure_cell(*cell), load=load, outcome_type=EpisodeOutcome,
        summarise=summarise, markdown=markdown, report=report_line,
        split={"train": CUBE_TO_ZONE.train_pairs, "held_out": CUBE_TO_ZONE.held_out_pairs})


if __name__ == "__main__":
    sys.exit(main())
