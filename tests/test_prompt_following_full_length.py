"""Full-length rollouts ("does the policy stay done?") and the independent other-prompt row's seeds
(``lerobot_histat.metrics.prompt_following``, ``benchmarks/icl_table.py``). No simulator: hand-made
``info["placed"]`` sequences and a fake env."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from _fake_rollout import FakeEnvConfig, ZeroPolicy

from lerobot_histat.envs.families.cube_to_zone import CUBE_TO_ZONE
from lerobot_histat.metrics.prompt_following import (
    EpisodeOutcome,
    independent_rollout_seeds,
    run_prompted_episodes,
    summarise,
    track_episode,
)
from lerobot_histat.metrics.stats import wilson_interval
from lerobot_histat.seeds import SPAN, first_seed, range_of

PROMPT = "CubeToZone-red-white-v1"  # a held-out pair
ENV = "CubeToZone-green-purple-v1"
OTHER = "CubeToZone-blue-yellow-v1"


def _placed(*tasks: str) -> np.ndarray:
    m = np.zeros((3, 3), dtype=bool)
    for t in tasks:
        v = CUBE_TO_ZONE.variants[t]
        m[CUBE_TO_ZONE.cubes.index(v.cube), CUBE_TO_ZONE.zones.index(v.zone)] = True
    return m


def _seq(*steps) -> list[np.ndarray]:
    """Each step: a tuple of the tasks placed then."""
    return [_placed(*s) for s in steps]


NONE = ()


def test_track_episode_records_first_step_and_whether_it_stays_done():
    # placed at step 3, stays to the end
    o = track_episode(_seq(NONE, NONE, (PROMPT,), (PROMPT,), (PROMPT,)), ENV, PROMPT, seed=7)
    assert (o.seed, o.placed, o.steps, o.full_length, o.steps_run) == (7, PROMPT, 3, True, 5)
    assert o.completed_prompt_task and o.prompt_task_first_step == 3 and o.prompt_task_at_end
    assert o.followed_prompt and not o.did_env_task and o.placed_at_end == [PROMPT]
    # placed at step 2, then undone (picked up again) and never placed again
    o = track_episode(_seq(NONE, (PROMPT,), NONE, NONE), ENV, PROMPT)
    assert o.prompt_task_first_step == 2 and o.prompt_task_at_end is False and o.placed_at_end == []
    assert o.prompt_task_per_step == "0100"  # when it was undone
    # undone, then placed again: still done at the end, first step unchanged
    o = track_episode(_seq((PROMPT,), NONE, (PROMPT,)), ENV, PROMPT)
    assert o.prompt_task_first_step == 1 and o.prompt_task_at_end and o.prompt_task_per_step == "101"
    # never placed
    o = track_episode(_seq(NONE, NONE), ENV, PROMPT)
    assert o.placed is None and o.steps == 2 and o.completed_prompt_task is False and not o.prompt_task_at_end


def test_first_pair_placed_judges_the_row_even_when_the_prompts_pair_comes_later():
    # the env's pair first, the prompt's later: does the env's task (first pair), yet completed the prompt's
    o = track_episode(_seq((ENV,), (ENV, PROMPT), (PROMPT,)), ENV, PROMPT)
    assert o.placed == ENV and o.did_env_task and not o.followed_prompt and o.steps == 1
    assert o.prompt_task_first_step == 2 and o.prompt_task_at_end and o.placed_at_end == [PROMPT]
    # another pair at the end as well as the prompt's
    o = track_episode(_seq((PROMPT,), (PROMPT, OTHER)), ENV, PROMPT)
    assert sorted(o.placed_at_end) == sorted([PROMPT, OTHER]) and o.prompt_task_at_end


def test_without_a_prompt_the_envs_pair_is_judged():
    o = track_episode(_seq(NONE, (ENV,), NONE), ENV, None)
    assert o.judged_task == ENV and o.prompt_task_first_step == 2 and o.prompt_task_at_end is False
    assert not o.followed_prompt and o.did_env_task


def test_stop_at_first_placement_reads_only_up_to_it():
    o = track_episode(_seq(NONE, (OTHER,), (PROMPT,)), ENV, PROMPT, full_length=False)
    assert (o.placed, o.steps, o.full_length) == (OTHER, 2, False)
    assert o.prompt_task_first_step is None and o.prompt_task_at_end is None and o.completed_prompt_task is None


def test_summary_reports_the_share_still_done_among_the_completed():
    outs = [track_episode(_seq((PROMPT,), (PROMPT,)), ENV, PROMPT),   # completed, stays
            track_episode(_seq((PROMPT,), (PROMPT,)), ENV, PROMPT),   # completed, stays
            track_episode(_seq(NONE, (PROMPT,)), ENV, PROMPT),        # completed at the last step, stays
            track_episode(_seq((PROMPT,), NONE), ENV, PROMPT),        # completed, undone
            track_episode(_seq(NONE, NONE), ENV, PROMPT),             # never (not in the denominator)
            track_episode(_seq((ENV,), (ENV,)), ENV, PROMPT)]         # another pair only
    s = summarise(outs)
    assert s["n"] == 6 and s["full_length"] == 6
    assert s["completed_prompt_task"]["k"] == 4 and s["completed_prompt_task"]["n"] == 6
    still = s["still_done_at_end"]
    assert (still["k"], still["n"], still["rate"]) == (3, 4, 0.75)
    assert still["ci95"] == pytest.approx(list(wilson_interval(3, 4)))
    assert s["first_completed_step_median"] == 1.0
    assert s["followed_prompt"]["k"] == 4 and s["did_env_task"]["k"] == 1 and s["placed_nothing"]["k"] == 1
    # none completed: an uninformative interval, not an error
    s0 = summarise([track_episode(_seq(NONE), ENV, PROMPT)])
    assert s0["still_done_at_end"] == {"k": 0, "n": 0, "rate": 0.0, "ci95": [0.0, 1.0]}
    # episodes that stopped at the first placement add no stays-done keys (old tables read the same)
    assert "still_done_at_end" not in summarise([EpisodeOutcome(0, ENV, PROMPT, PROMPT, 4)])


def test_outcomes_round_trip_through_the_tables_json_old_files_included():
    o = track_episode(_seq(NONE, (PROMPT,), NONE), ENV, PROMPT, seed=3)
    back = EpisodeOutcome(**json.loads(json.dumps(o.__dict__)))
    assert back == o
    old = {"seed": 1, "env_task": ENV, "prompt_task": PROMPT, "placed": None, "steps": 100}
    assert EpisodeOutcome(**old).full_length is False and EpisodeOutcome(**old).completed_prompt_task is None


# -- the rollout loop, with a fake env (no simulator) -------------------------------------------------------

def _run(full_length: bool, prompt_seed=None):
    script = {10: _seq(NONE, (PROMPT,), (PROMPT,), NONE, NONE, NONE),       # done at 2, undone at 4
              11: _seq(NONE, NONE, NONE, (PROMPT,), (PROMPT,), (PROMPT,)),  # done at 4, stays
              12: _seq(*[NONE] * 6)}                                        # never
    cfg = FakeEnvConfig(task=ENV, describe=lambda t: CUBE_TO_ZONE.variants[t].description,
                        info_of=lambda placed: {"placed": placed}, script=script, episode_length=6)
    policy, identity = ZeroPolicy(), (lambda x: x)
    out = run_prompted_episodes(policy, identity, identity, cfg, ENV, [10, 11, 12], PROMPT, batch_size=2,
                                full_length=full_length, prompt_seed=prompt_seed)
    return out, policy, cfg


def test_full_length_runs_every_episode_to_the_step_limit():
    out, policy, cfg = _run(full_length=True)
    assert [o.seed for o in out] == [10, 11, 12] and all(o.full_length and o.steps_run == 6 for o in out)
    assert [e.steps_taken for e in cfg.made] == [12, 6]  # 6 steps a batch (none past truncation); 2 batches
    assert [(o.prompt_task_first_step, o.prompt_task_at_end) for o in out] == [(2, False), (4, True), (None, False)]
    assert [o.placed for o in out] == [PROMPT, PROMPT, None] and [o.steps for o in out] == [2, 4, 6]
    s = summarise(out)
    assert (s["still_done_at_end"]["k"], s["still_done_at_end"]["n"]) == (1, 2)
    # the policy is told the env's own task text; the prompt's pair is picked by prompt_task, restored after
    assert policy.tasks_seen == {CUBE_TO_ZONE.variants[ENV].description} and policy.config.prompt_task is None


def test_stop_at_first_placement_is_unchanged_and_prompt_draws_are_seeded_per_batch():
    out, policy, cfg = _run(full_length=False)
    assert [(o.placed, o.steps, o.full_length) for o in out] == [(PROMPT, 2, False), (PROMPT, 4, False),
                                                                   (None, 6, False)]
    assert [e.steps_taken for e in cfg.made] == [10, 4]  # the first batch stops once both placed (step 4)
    assert policy.seeds_at_reset == [1000, 1000]  # the policy's own prompt stream at every batch (paired rows)
    _out, policy, _cfg = _run(full_length=False, prompt_seed=300_000)
    assert policy.seeds_at_reset == [300_000, 300_002] and policy.config.seed == 1000  # own draws; restored


# -- the independent row's seeds -----------------------------------------------------------------------------

@pytest.mark.parametrize("purpose", ["validation", "test"])
@pytest.mark.parametrize("n", [1, 9, 17, 50, 1000])
def test_independent_seeds_are_disjoint_from_the_paired_rows_and_inside_the_range(purpose, n):
    paired, indep = set(), []
    for held_out, pairs in ((False, CUBE_TO_ZONE.train), (True, CUBE_TO_ZONE.held_out)):
        for k in range(len(pairs)):
            paired.update(CUBE_TO_ZONE.rollout_seeds(purpose, held_out, k, n))
            indep += independent_rollout_seeds(purpose, held_out, k, n)
    assert len(indep) == len(set(indep)) == n * len(CUBE_TO_ZONE.variants)  # no two cells share a seed
    assert not paired & set(indep)
    assert range_of(indep) == purpose
    assert all(first_seed(purpose) <= s < first_seed(purpose) + SPAN for s in indep)


def test_independent_seeds_refuse_what_would_leave_their_block_or_range():
    for bad in (dict(purpose="prompts"), dict(purpose="demonstrations"), dict(purpose="test_2026"),
                dict(n=1001), dict(n=0), dict(k=30), dict(k=-1)):
        kw = {"purpose": "test", "held_out": True, "k": 0, "n": 10, **bad}
        with pytest.raises(ValueError):
            independent_rollout_seeds(**kw)
    # the last pair that fits the held-out block ends at the range's last seed
    last = independent_rollout_seeds("test", True, 29, 1000)
    assert last[-1] == first_seed("test") + SPAN - 1


def test_the_table_gives_the_independent_row_its_own_seeds_and_keeps_full_length_cells_apart(tmp_path):
    from benchmarks.icl_table import INDEPENDENT_ROWS, ROWS, markdown, parse_args, seeds_for
    from lerobot_histat.bench.prompt_table import cell_path

    a = parse_args(["--prompt_root", "x", "--seeds", "validation", "--full_length"])
    assert a.full_length and not parse_args(["--prompt_root", "x"]).full_length
    assert "other_prompt" in ROWS and "other_prompt_independent" in ROWS and INDEPENDENT_ROWS
    for col in ("trained", "held_out"):
        for k in range(3):
            right = seeds_for(col, "right_prompt", k, 17, a)
            assert seeds_for(col, "other_prompt", k, 17, a) == right  # the old row: paired
            indep = seeds_for(col, "other_prompt_independent", k, 17, a)
            assert not set(right) & set(indep) and range_of(indep) == "validation"
    paths = {cell_path(tmp_path, "right_prompt", "trained", full) for full in (True, False)}
    assert len(paths) == 2
    s = summarise([track_episode(_seq((PROMPT,), NONE), ENV, PROMPT), track_episode(_seq((PROMPT,)), ENV, PROMPT)])
    md = markdown({"other_prompt_independent_trained": s, "right_prompt_trained": s}, a)
    assert "still placed at the end 1/2 = 50%" in md and "follows the prompt 2/2" in md


def test_the_table_writes_its_result_from_resumed_cells_and_refuses_missing_prompts(tmp_path, monkeypatch):
    import benchmarks.icl_table as table
    from lerobot_histat.bench.prompt_table import cell_path, read_or_measure_cell

    work, out = tmp_path / "work", tmp_path / "res" / "table.json"
    outs = [track_episode(_seq(NONE, (PROMPT,)), PROMPT, PROMPT, seed=1), track_episode(_seq(NONE), PROMPT, PROMPT)]
    read_or_measure_cell(cell_path(work, "replay", "held_out", False), EpisodeOutcome, lambda: outs)
    monkeypatch.setattr(table, "prompt_demos", lambda a: (None, {}))  # no prompt dataset

    def must_not_run(*args):
        raise AssertionError("a cell with a file must not be measured again")

    monkeypatch.setattr(table, "measure_cell", must_not_run)
    argv = ["--prompt_root", str(tmp_path / "none"), "--rows", "replay,bc", "--columns", "held_out",
            "--work_dir", str(work), "--out", str(out)]
    assert table.main(argv) == 0
    res = json.loads(out.read_text())
    assert res["command"] == "python benchmarks/icl_table.py " + " ".join(argv)
    assert set(res["cells"]) == {"replay_held_out"}  # bc: no --bc_checkpoint, left out
    assert res["cells"]["replay_held_out"]["did_env_task"]["k"] == 1
    assert res["split"]["held_out"] == [list(p) for p in CUBE_TO_ZONE.held_out_pairs]
    assert "1/2 = 50%" in res["markdown"] and out.with_suffix(".md").read_text().strip() == res["markdown"]
    with pytest.raises(SystemExit, match="no demonstration of"):  # a cell to measure lacks its prompts
        table.main([*argv[:5], "trained", *argv[6:]])
    with pytest.raises(SystemExit, match="unknown rows"):
        table.main([*argv[:2], "--rows", "nope"])


def test_outcome_fields_are_all_json_serialisable():
    o = track_episode(_seq((PROMPT, OTHER)), ENV, PROMPT)
    assert set(json.loads(json.dumps(o.__dict__))) == {f.name for f in dataclasses.fields(EpisodeOutcome)}
