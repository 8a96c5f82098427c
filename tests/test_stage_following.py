"""Scoring StackOrder rollouts per stage (``lerobot_histat.metrics.stage_following``), the resumable cells the
in-context tables share (``lerobot_histat.bench.prompt_table``) and ``benchmarks/icl_stack_table.py``'s rows.
No simulator: hand-made ``info["on"]`` sequences and a fake env."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from _fake_rollout import FakeEnvConfig, ZeroPolicy

from lerobot_histat.bench.prompt_table import cell_path, measure_cells, read_or_measure_cell
from lerobot_histat.envs.families.stack_order import STACK_ORDER
from lerobot_histat.metrics.stage_following import (
    StageOutcome,
    replay_stage_prompts,
    run_stage_episodes,
    summarise_stages,
    track_stages,
)
from lerobot_histat.metrics.stats import wilson_interval
from lerobot_histat.seeds import range_of

RGB = "StackOrder-red-green-blue-v1"  # stage 1: green on red; stage 2: blue on green
BRG = "StackOrder-blue-red-green-v1"  # stage 1: red on blue; stage 2: green on red
GRB = "StackOrder-green-red-blue-v1"  # a held-out order: red on green, then blue on red


def _on(*pairs: tuple[str, str]) -> np.ndarray:
    """``info["on"]`` with each ``(upper, lower)`` cube resting on the other."""
    m = np.zeros((3, 3), dtype=bool)
    for upper, lower in pairs:
        m[STACK_ORDER.cubes.index(upper), STACK_ORDER.cubes.index(lower)] = True
    return m


NONE = ()
G_ON_R = (("green", "red"),)
RGB_TOWER = (("green", "red"), ("blue", "green"))
B_ON_G = (("blue", "green"),)
R_ON_B = (("red", "blue"),)


def _seq(*steps) -> list[np.ndarray]:
    """Each step: the (upper, lower) pairs resting then."""
    return [_on(*s) for s in steps]


# -- tracking one episode --------------------------------------------------------------------------------------

def test_stage_one_then_two_with_first_steps_and_early_stop():
    seq = _seq(NONE, G_ON_R, G_ON_R, RGB_TOWER, RGB_TOWER, NONE)
    o = track_stages(seq, RGB, RGB, seed=5)  # full length: every step read
    assert (o.seed, o.max_stages, o.stage_first_steps, o.stages_at_end, o.steps_run) == (5, 2, [2, 4], 0, 6)
    assert o.stages_per_step == "011220" and o.env_stages_per_step == o.stages_per_step
    assert o.reached(1) and o.reached(2) and o.full_length
    # stopped at the judged order's 2 stages: the steps after it are not read (the loop stops there)
    o = track_stages(seq, RGB, RGB, full_length=False)
    assert (o.max_stages, o.stage_first_steps, o.stages_at_end, o.steps_run) == (2, [2, 4], 2, 4)
    assert not o.full_length and o.stayed_done is None
    # never anything: no first steps, zero stages; an empty episode reads the same
    o = track_stages(_seq(NONE, NONE), RGB, RGB)
    assert (o.max_stages, o.stage_first_steps, o.stages_at_end, o.steps_run) == (0, [None, None], 0, 2)
    assert track_stages([], RGB, None).steps_run == 0


def test_a_stage_lost_at_the_end_is_not_still_done():
    # both stages at step 2, the top cube knocked off at step 3: stage 1 at the end
    o = track_stages(_seq(G_ON_R, RGB_TOWER, G_ON_R), RGB, RGB)
    assert (o.max_stages, o.stages_at_end, o.stayed_done) == (2, 1, False)
    # the whole tower down, then rebuilt: done at the end, first steps unchanged
    o = track_stages(_seq(RGB_TOWER, NONE, RGB_TOWER), RGB, RGB)
    assert (o.stage_first_steps, o.stages_at_end, o.stayed_done) == ([1, 1], 2, True)
    # stage 1 only, ever: not completed, so not in the "stays done" question at all
    assert track_stages(_seq(G_ON_R, G_ON_R), RGB, RGB).stayed_done is None


def test_the_top_cube_on_the_middle_before_stage_one_counts_nothing():
    o = track_stages(_seq(B_ON_G, B_ON_G, RGB_TOWER), RGB, RGB)
    assert o.stages_per_step == "002"
    # stage 1 and stage 2 first held at the same step, when the middle cube went under the top one
    assert o.stage_first_steps == [3, 3] and o.max_stages == 2


def test_another_orders_prompt_is_judged_by_the_prompt_and_the_env_order_tracked_beside_it():
    # the env is BRG (red on blue, then green on red); the prompt shows RGB (green on red, blue on green)
    seq = _seq(R_ON_B, R_ON_B, G_ON_R, RGB_TOWER)
    o = track_stages(seq, BRG, RGB, full_length=False)
    assert o.judged_task == RGB and o.stages_per_step == "0012" and o.env_stages_per_step == "1100"
    assert (o.max_stages, o.stage_first_steps) == (2, [3, 4])
    assert (o.env_max_stages, o.env_stage_first_steps, o.env_stages_at_end) == (1, [1, None], 0)
    # the env's order reaching both stages does not stop an episode judged by the prompt's order (its top
    # pair, green on red, is the prompt's stage 1: one stage of the prompt's order)
    brg_tower = (("red", "blue"), ("green", "red"))
    o = track_stages(_seq(brg_tower, brg_tower, NONE), BRG, RGB, full_length=False)
    assert o.steps_run == 3 and o.env_max_stages == 2 and o.max_stages == 1 and o.stages_per_step == "110"
    # without a prompt the env's order is the judged one
    o = track_stages(_seq(R_ON_B, brg_tower), BRG, None, full_length=False)
    assert o.judged_task == BRG and (o.max_stages, o.steps_run) == (2, 2) and o.stages_per_step == "12"


# -- the summary -----------------------------------------------------------------------------------------------

def test_summary_counts_intervals_and_the_share_still_done():
    outs = [track_stages(_seq(G_ON_R, RGB_TOWER, RGB_TOWER), BRG, RGB),  # both, stays
            track_stages(_seq(RGB_TOWER, G_ON_R), BRG, RGB),             # both at step 1, lost the top
            track_stages(_seq(NONE, G_ON_R), BRG, RGB),                  # stage 1 only
            track_stages(_seq(R_ON_B, R_ON_B), BRG, RGB),                # the env's order's stage 1 only
            track_stages(_seq(NONE, NONE), BRG, RGB)]                    # nothing
    s = summarise_stages(outs)
    assert s["n"] == 5 and s["full_length"] == 5
    assert (s["stage_1"]["k"], s["stage_2"]["k"], s["env_stage_1"]["k"], s["env_stage_2"]["k"]) == (3, 2, 1, 0)
    assert s["stage_1"]["ci95"] == pytest.approx(list(wilson_interval(3, 5)))
    assert s["stage_1"]["rate"] == pytest.approx(0.6) and s["stage_2"]["n"] == 5
    assert s["stage_1_first_step_median"] == 1.0 and s["stage_2_first_step_median"] == 1.5
    assert s["completed_both"]["k"] == 2 and s["completed_both"]["n"] == 5
    still = s["still_done_at_end"]
    assert (still["k"], still["n"], still["rate"]) == (1, 2, 0.5)
    assert still["ci95"] == pytest.approx(list(wilson_interval(1, 2)))
    # of the episodes that built a stage, the ones where it still stands at the end (a lost top keeps stage 1)
    assert (s["stage_1_standing_at_end"]["k"], s["stage_1_standing_at_end"]["n"]) == (3, 3)
    assert (s["stage_2_standing_at_end"]["k"], s["stage_2_standing_at_end"]["n"]) == (1, 2)
    knocked = summarise_stages([track_stages(_seq(G_ON_R, NONE), BRG, RGB), *outs[:1]])
    assert (knocked["stage_1_standing_at_end"]["k"], knocked["stage_1_standing_at_end"]["n"]) == (1, 2)
    # none completed: an uninformative interval, not an error; stopped episodes add no stays-done keys
    s0 = summarise_stages([track_stages(_seq(NONE), RGB, RGB)])
    assert s0["still_done_at_end"] == {"k": 0, "n": 0, "rate": 0.0, "ci95": [0.0, 1.0]}
    s1 = summarise_stages([track_stages(_seq(RGB_TOWER), RGB, RGB, full_length=False)])
    assert "still_done_at_end" not in s1 and s1["stage_2"]["k"] == 1
    assert summarise_stages([])["stage_1"] == {"k": 0, "n": 0, "rate": 0.0, "ci95": [0.0, 1.0]}


# -- the resumable cells ---------------------------------------------------------------------------------------

def test_a_cells_outcomes_are_written_once_and_read_back_instead_of_rerun(tmp_path):
    outs = [track_stages(_seq(NONE, G_ON_R, RGB_TOWER), BRG, RGB, seed=7), track_stages([], RGB, None, seed=8)]
    path = cell_path(tmp_path, "right_prompt", "trained", False)
    got, seconds = read_or_measure_cell(path, StageOutcome, lambda: outs, {"seeds": "validation"})
    assert got == outs and seconds is not None and path.exists()
    saved = json.loads(path.read_text())
    assert saved["seeds"] == "validation" and len(saved["episodes"]) == 2
    assert set(saved["episodes"][0]) == {f.name for f in dataclasses.fields(StageOutcome)}

    def must_not_run():
        raise AssertionError("a cell with a file must not be measured again")

    back, seconds = read_or_measure_cell(path, StageOutcome, must_not_run)
    assert back == outs and seconds is None


def test_a_cell_measured_with_another_checkpoint_or_seeds_is_refused_not_passed_off(tmp_path):
    from lerobot_histat.bench.prompt_table import cell_meta, checkpoint_id

    step = tmp_path / "checkpoints" / "002400" / "pretrained_model"
    step.mkdir(parents=True)
    (tmp_path / "checkpoints" / "last").symlink_to("002400")
    last = tmp_path / "checkpoints" / "last" / "pretrained_model"
    assert checkpoint_id(str(last)) == {"path": str(step.resolve()), "model_sha256_16": None}
    assert checkpoint_id(None) is None
    (step / "model.safetensors").write_bytes(b"weights")
    first = checkpoint_id(str(last))["model_sha256_16"]
    (step / "model.safetensors").write_bytes(b"retrained")  # the same folder, new weights: told apart
    assert first and checkpoint_id(str(last))["model_sha256_16"] not in (None, first)
    path = cell_path(tmp_path, "right_prompt", "trained", False)
    outs = [track_stages(_seq(RGB_TOWER), RGB, RGB, seed=1)]
    meta = {"seeds": "test", "episodes_per_cell": 50, "checkpoint": checkpoint_id(str(last))}
    read_or_measure_cell(path, StageOutcome, lambda: outs, meta)
    assert read_or_measure_cell(path, StageOutcome, lambda: [], meta)[0] == outs  # the same run: read back
    for change in ({"checkpoint": checkpoint_id(str(tmp_path))}, {"seeds": "validation"}, {"episodes_per_cell": 100}):
        with pytest.raises(SystemExit, match="delete it to measure the cell again") as e:
            read_or_measure_cell(path, StageOutcome, lambda: [], {**meta, **change})
        assert str(path) in str(e.value)
    # an old file without a key is read back (files from before the key was kept) ...
    assert read_or_measure_cell(path, StageOutcome, lambda: [], {"batch": 3})[0] == outs
    # ... except one with a default: this file was measured without snapping the gripper
    assert read_or_measure_cell(path, StageOutcome, lambda: [], {"snap_binary_actions": False})[0] == outs
    with pytest.raises(SystemExit, match="snap_binary_actions=False, not this run's snap_binary_actions=True"):
        read_or_measure_cell(path, StageOutcome, lambda: [], {**meta, "snap_binary_actions": True})
    # each row is keyed to its own checkpoint
    from benchmarks.icl_stack_table import PROMPTED_ROWS, parse_args
    a = parse_args(["--prompt_root", "x", "--checkpoint", str(last), "--bc_checkpoint", "b"])
    assert cell_meta(a, "right_prompt", PROMPTED_ROWS)["checkpoint"]["path"] == str(step.resolve())
    assert cell_meta(a, "bc", PROMPTED_ROWS)["checkpoint"] == checkpoint_id("b")
    assert cell_meta(a, "replay", PROMPTED_ROWS)["checkpoint"] is None
    assert cell_meta(a, "right_prompt", PROMPTED_ROWS)["snap_binary_actions"] is False
    snapping = parse_args(["--prompt_root", "x", "--checkpoint", str(last), "--snap_binary_actions"])
    assert cell_meta(snapping, "right_prompt", PROMPTED_ROWS)["snap_binary_actions"] is True


def test_measure_cells_resumes_skips_and_measures_only_the_columns_asked(tmp_path):
    measured = []

    def measure(row, col):
        measured.append((row, col))
        return [track_stages(_seq(RGB_TOWER), RGB, RGB, seed=len(measured))]

    kw = dict(work=tmp_path, full_length=False, measure=measure, outcome_type=StageOutcome,
              summarise=summarise_stages, skip=lambda r, c: r == "oracle" and c == "held_out")
    rows, cols = ["right_prompt", "oracle"], ["trained", "held_out"]
    cells, timing = measure_cells(rows, cols, measure_now=["trained"], **kw)
    assert measured == [("right_prompt", "trained"), ("oracle", "trained")]
    assert set(cells) == set(timing) == {"right_prompt_trained", "oracle_trained"}
    # a second run reads the trained cells back, measures the held-out one asked for now, never the oracle's
    cells, timing = measure_cells(rows, cols, measure_now=["held_out"], **kw)
    assert measured[2:] == [("right_prompt", "held_out")] and set(timing) == {"right_prompt_held_out"}
    assert set(cells) == {"right_prompt_trained", "oracle_trained", "right_prompt_held_out"}
    assert cells["right_prompt_trained"]["stage_2"]["k"] == 1
    # full-length cells are kept apart: nothing of the above resumes them
    assert not cell_path(tmp_path, "right_prompt", "trained", True).exists()


# -- the rollout loop and the replay, with a fake env (no simulator) -------------------------------------------

def _env_config(task: str) -> FakeEnvConfig:
    return FakeEnvConfig(task=task, describe=lambda t: STACK_ORDER.variants[t].description,
                         info_of=lambda on: {"on": on[None]}, script=SCRIPT)


SCRIPT = {10: _seq(G_ON_R, RGB_TOWER, NONE, NONE, NONE),        # the prompt's order done at 2, then lost
          11: _seq(R_ON_B, R_ON_B, G_ON_R, RGB_TOWER, RGB_TOWER),  # the env's stage 1, then the prompt's at 4
          12: _seq(NONE)}                                        # nothing


def _run(full_length: bool):
    cfg = _env_config(BRG)
    policy, identity = ZeroPolicy(), (lambda x: x)
    out = run_stage_episodes(policy, identity, identity, cfg, BRG, [10, 11, 12], RGB, batch_size=2,
                             full_length=full_length)
    return out, policy, cfg


def test_rollouts_stop_at_the_judged_orders_two_stages_unless_full_length():
    out, policy, cfg = _run(full_length=False)
    assert [o.seed for o in out] == [10, 11, 12]
    assert [(o.max_stages, o.steps_run, o.stages_at_end) for o in out] == [(2, 2, 2), (2, 4, 2), (0, 5, 0)]
    assert out[1].env_max_stages == 1 and out[1].env_stage_first_steps == [1, None]
    assert [e.steps_taken for e in cfg.made] == [4 + 5, 4]  # the first batch stops once both have 2 stages
    # the policy picks its prompt by the prompt's order's text and is told the env's own; restored after
    assert policy.prompt_tasks_seen == {STACK_ORDER.variants[RGB].description}
    assert policy.tasks_seen == {STACK_ORDER.variants[BRG].description} and policy.config.prompt_task is None

    out, _policy, cfg = _run(full_length=True)
    assert all(o.full_length and o.steps_run == 5 for o in out)
    assert [(o.stages_at_end, o.stayed_done) for o in out] == [(0, False), (2, True), (0, None)]
    assert [e.steps_taken for e in cfg.made] == [10, 5]


def test_replay_stops_each_episode_at_the_prompts_two_stages():
    cfg = _env_config(RGB)
    actions = [np.zeros((4, 7), np.float32)]  # a 4-step demonstration
    out = replay_stage_prompts(cfg, RGB, [10, 11], actions, RGB)
    assert [(o.steps_run, o.max_stages) for o in out] == [(2, 2), (4, 2)] and cfg.made[0].steps_taken == 6
    out = replay_stage_prompts(dataclasses.replace(cfg, made=[]), RGB, [10], actions, RGB, full_length=True)
    assert (out[0].steps_run, out[0].stages_at_end, out[0].stayed_done) == (4, 0, False)  # the demo's length


# -- the benchmark's rows --------------------------------------------------------------------------------------

def test_the_stack_table_gives_the_other_prompt_row_its_own_seeds_and_an_unconfounded_env_order(tmp_path):
    from benchmarks.icl_stack_table import (
        COLUMNS,
        INDEPENDENT_ROWS,
        PROMPTED_ROWS,
        ROWS,
        env_variant,
        markdown,
        parse_args,
        seeds_for,
    )
    from lerobot_histat.bench.prompt_table import missing_prompts

    a = parse_args(["--prompt_root", "x", "--seeds", "validation", "--episodes", "9"])
    assert set(ROWS) == {"right_prompt", "other_prompt_independent", "bc", "oracle", "replay"}
    assert a.rows.split(",") == list(ROWS) and not a.full_length
    paired, indep = set(), set()
    for col, orders in COLUMNS.items():
        for k, v in enumerate(orders):
            right = seeds_for(col, "right_prompt", k, 9, a)
            assert right == STACK_ORDER.rollout_seeds("validation", col != "trained", k, 9)
            own = seeds_for(col, "other_prompt_independent", k, 9, a)
            assert range_of(own) == range_of(right) == "validation"
            paired.update(right)
            indep.update(own)
            env_v = env_variant("other_prompt_independent", v, k)
            assert env_variant("right_prompt", v, k) == v and env_v != v
            # the env's order's stage 1 (its middle on its bottom) is no pair of the prompt's tower, so
            # "did the env's order" cannot be scored by building the prompt's tower
            prompt_pairs = {(v.middle, v.bottom), (v.top, v.middle)}
            assert (env_v.middle, env_v.bottom) not in prompt_pairs
    assert not paired & indep and INDEPENDENT_ROWS == ("other_prompt_independent",)
    with_prompts = (*PROMPTED_ROWS, "replay")
    assert missing_prompts(["replay"], ["held_out"], COLUMNS, with_prompts, {RGB: []}) == [
        v.task for v in STACK_ORDER.held_out]
    assert missing_prompts(["bc"], ["held_out"], COLUMNS, with_prompts, {}) == []

    s = summarise_stages([track_stages(_seq(G_ON_R, RGB_TOWER), BRG, RGB),
                          track_stages(_seq(R_ON_B, RGB_TOWER, NONE), BRG, RGB)])
    md = markdown({"other_prompt_independent_trained": s, "replay_held_out": s}, a)
    assert "follows the prompt: stage 1 2/2 = 100%" in md and "does the env's order: stage 1 1/2 = 50%" in md
    assert "still both at the end 1/2 = 50%" in md and "not run" in md
    assert "stage 1 still standing at the end 1/2 = 50%" in md


def test_the_stack_table_writes_its_result_from_resumed_cells(tmp_path, monkeypatch):
    import benchmarks.icl_stack_table as table

    work, out = tmp_path / "work", tmp_path / "res" / "table.json"
    outs = [track_stages(_seq(G_ON_R, RGB_TOWER), RGB, RGB, seed=1), track_stages(_seq(NONE), RGB, RGB, seed=2)]
    read_or_measure_cell(cell_path(work, "replay", "trained", True), StageOutcome, lambda: outs)
    monkeypatch.setattr(table, "prompt_demos", lambda a: (None, {}))  # no prompt dataset: nothing to measure

    def must_not_run(*args):
        raise AssertionError("a cell with a file must not be measured again")

    monkeypatch.setattr(table, "measure_cell", must_not_run)
    argv = ["--prompt_root", str(tmp_path / "none"), "--rows", "replay", "--columns", "trained", "--full_length",
            "--work_dir", str(work), "--out", str(out)]
    assert table.main(argv) == 0
    res = json.loads(out.read_text())
    assert res["command"] == "python benchmarks/icl_stack_table.py " + " ".join(argv)
    assert "git" in res["machine"] and res["full_length"] and res["seeds"] == "test"
    assert res["split"]["held_out"] == [list(o) for o in STACK_ORDER.held_out_orders]
    assert "error" in res["data"]["prompts"]  # the fingerprint of a dataset that is not there says so
    assert set(res["cells"]) == {"replay_trained"} and res["seconds_measured_now"] == {}
    assert res["cells"]["replay_trained"]["still_done_at_end"]["k"] == 1
    assert out.with_suffix(".md").read_text().strip() == res["markdown"]
    assert "stage 2 1/2 = 50%" in res["markdown"]
    # a cell to measure without the prompts it needs: refused before anything runs
    with pytest.raises(SystemExit, match="no demonstration of"):
        table.main([*argv[:5], "held_out", *argv[6:]])
