"""The comparison suite (``lerobot-histat-suite``): the plan, and the ``tiny`` profile end to end through the
real recorder, ``lerobot-train`` and ``lerobot-eval`` (PickCube, two configurations), including a rerun that
keeps a finished run and restarts an interrupted one from nothing."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_histat.suite.lerobot_cli import read_eval_info
from lerobot_histat.suite.plan import TABLES, plan
from lerobot_histat.suite.profiles import get_profile


def test_plan_shares_identical_trainings_between_tables_and_keeps_seeds_apart():
    cpu = get_profile("cpu")
    runs = plan(cpu, ["main", "act", "ablation", "codebook"])
    ids = [r.run_id for r in runs]
    assert len(ids) == len(set(ids))
    # HiST-AT's default appears in main, ablation ("+ both") and codebook ((64, 16) and lambda_temp 0.02),
    # and is trained once per seed and task
    histat_pick = [r for r in runs if r.task == "PickCube" and r.config.policy_type == "icrt_histat"
                   and r.config.args == ("--policy.tokenizer.type=histat",)]
    assert len(histat_pick) == len(cpu.train_seeds)
    main_rows = len(TABLES["main"][1]) * len(cpu.train_seeds)
    assert len(plan(cpu, ["main"], ["PickCube"])) == main_rows
    assert len({r.train_seed for r in runs}) == 3
    with pytest.raises(ValueError, match="unknown tables"):
        plan(cpu, ["nope"])
    with pytest.raises(ValueError, match="unknown tasks"):
        plan(cpu, ["main"], ["NoSuchTask"])
    with pytest.raises(ValueError, match="unknown suite profile"):
        get_profile("huge")


def test_the_in_context_family_trains_with_its_object_pointer_and_single_tasks_without():
    """CubeToZone's runs get the family's policy options (the pointer picking from the prompt; from the decoder
    state for the BC-Transformer, which has no prompt); PickCube's runs get none, so their ids are unchanged."""
    from lerobot_histat.envs.families.cube_to_zone import CUBE_TO_ZONE

    runs = {(r.task, r.config.name): r for r in plan(get_profile("cpu"), ["main"]) if r.train_seed == 1}
    histat = runs[("CubeToZone", "ICRT + HiST-AT")].train_args()
    assert "--policy.object_pointer_source=prompt" in histat
    assert any(a.startswith("--policy.object_pointer_groups=") for a in histat)
    bc = next(r for (task, _), r in runs.items() if task == "CubeToZone" and not r.config.uses_prompt
              and r.config.policy_type == "icrt_histat").train_args()
    assert "--policy.object_pointer_source=decoder" in bc
    assert not any("object_pointer" in a for (task, _), r in runs.items() if task == "PickCube" for a in r.train_args())
    # the family's recipe: its prompt frames for prompted runs (the BC-Transformer reads none) and its own steps
    assert f"--policy.max_prompt_steps={CUBE_TO_ZONE.max_prompt_steps}" in histat and CUBE_TO_ZONE.max_prompt_steps > 0
    assert not any("max_prompt_steps" in a for a in bc)
    assert runs[("CubeToZone", "ICRT + HiST-AT")].steps == 3000 and runs[("PickCube", "ICRT + HiST-AT")].steps == 1500
    assert CUBE_TO_ZONE.record_args == [f"--after_success_steps={CUBE_TO_ZONE.after_success_steps}"]
    assert CUBE_TO_ZONE.after_success_steps > 0


def test_read_eval_info_refuses_a_layout_it_does_not_know(tmp_path):
    (tmp_path / "eval_info.json").write_text(json.dumps({"overall": {"pc_success": 50.0}}))
    with pytest.raises(ValueError, match="eval_info.json layout"):
        read_eval_info(tmp_path)
    with pytest.raises(FileNotFoundError):
        read_eval_info(tmp_path / "missing")


def _suite_cmd(tmp_path: Path, only: str) -> list[str]:
    return [str(Path(sys.executable).parent / "lerobot-histat-suite"), "--profile", "tiny",
            "--tables", "main,smoothness,runtime", "--tasks", "PickCube", "--only", only,
            "--work_dir", str(tmp_path / "work"), "--results_dir", str(tmp_path / "results")]


def _suite(tmp_path: Path, only: str) -> subprocess.CompletedProcess:
    return subprocess.run(_suite_cmd(tmp_path, only), capture_output=True, text=True, timeout=900)


@pytest.mark.timeout(900)
def test_tiny_profile_records_trains_evaluates_resumes_and_writes_tables(tmp_path):
    first = _suite(tmp_path, "icrt_histat-histat")
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    runs = tmp_path / "results" / "runs"
    (histat_json,) = runs.glob("PickCube__icrt_histat-histat__*.json")
    histat = json.loads(histat_json.read_text())
    col = histat["columns"]["task"]
    assert col["episodes"] == 1 and col["successes"] in (0, 1) and col["eval_s"] > 0
    assert histat["train_command"][0].endswith("lerobot-train") and "--seed=1" in histat["train_command"]
    # evaluated by lerobot-eval on the test range of lerobot_histat.seeds
    assert any(a == "--seed=200000" for a in col["commands"][0])
    assert Path(histat["checkpoint"], "model.safetensors").is_file()
    recorded = json.loads((tmp_path / "work/data/PickCube/train/.suite_recorded.json").read_text())
    assert recorded["episodes_per_task"] == 2
    # Convergence: a checkpoint every val_every (2) of the 4 steps, scored on the validation demonstrations,
    # then only the last one kept; scoring it again gives the curve's last value (same frames and prompts).
    val = json.loads((tmp_path / "work/data/PickCube/validation/.suite_recorded.json").read_text())
    assert val["episodes_per_task"] == 2 and "--seed=100000" in val["command"]
    curve = histat["validation_curve"]
    assert [c["step"] for c in curve] == [2, 4] and all(0 < c["l1"] < 10 and c["frames"] > 0 for c in curve)
    kept = sorted(d.name for d in Path(histat["checkpoint"]).parents[1].iterdir())
    assert kept == ["000004", "last"]
    from lerobot_histat.metrics.validation_loss import validation_l1

    again = validation_l1(histat["checkpoint"], tmp_path / "work/data/PickCube/validation",
                          "local/suite_PickCube_validation", batches=1, batch_size=2)
    assert again["l1"] == pytest.approx(curve[-1]["l1"], rel=1e-5) and again["frames"] == curve[-1]["frames"]

    # An interrupted run (its work folder without a result) restarts from nothing; the finished one is kept.
    act_work = [r for r in plan(get_profile("tiny"), ["main"], ["PickCube"]) if r.config.policy_type == "act"][0]
    stale = tmp_path / "work" / "runs" / act_work.run_id / "train" / "half_written_checkpoint"
    stale.mkdir(parents=True)
    mtime = histat_json.stat().st_mtime_ns
    second = _suite(tmp_path, "icrt_histat-histat,__act__")
    assert second.returncode == 0, second.stdout[-3000:] + second.stderr[-3000:]
    assert "1 to do" in second.stdout  # the finished HiST-AT run is not in the plan's to-do
    assert histat_json.stat().st_mtime_ns == mtime
    assert not stale.exists()
    act = json.loads((runs / f"{act_work.run_id}.json").read_text())
    assert act["policy_type"] == "act" and act["columns"]["task"]["episodes"] == 1

    md = (tmp_path / "results" / "tables.md").read_text()
    assert "| ICRT + HiST-AT | " in md and "| LeRobot ACT | " in md
    assert "| ICRT + MLP | not run |" in md
    assert "- PickCube: 0 of 1 pairs differ at 0.05 after Holm: none; closest of the rest: ICRT + HiST-AT" in md
    hist_row = next(ln for ln in md.splitlines() if ln.startswith("| HiST-AT | PickCube |") and "0.11" in ln)
    assert "not run" not in hist_row  # its smoothness was computed from the trained checkpoint
    assert (tmp_path / "results" / "success.png").stat().st_size > 1000
    rows = json.loads((tmp_path / "results" / "tables.json").read_text())
    # the main table reports test seeds; its rows (and the plot's panel titles) say so
    assert {r["seed_range"] for r in rows if r.get("table") == "main"} == {"test"}
    runtime = next(r for r in rows if r.get("table") == "runtime" and r["tokenizer"] == "histat")
    assert [s for s, _ in runtime["validation_curve"]] == [2, 4] and runtime["steps_to_fixed_l1"] is None
    assert "not measured: the other tokenizer has none" in md  # LipVQ-VAE was not run here

    # The smoothness was stored in the run's JSON while its checkpoint was there: a checkout without the
    # checkpoints (they stay out of git) writes the same table from the JSONs alone.
    assert json.loads(histat_json.read_text())["smoothness"]["n_latents"] > 0
    shutil.rmtree(tmp_path / "work" / "runs")
    report = subprocess.run([*_suite_cmd(tmp_path, "icrt_histat-histat"), "--report_only"], capture_output=True,
                            text=True, timeout=600)
    assert report.returncode == 0, report.stdout[-3000:] + report.stderr[-3000:]
    assert hist_row in (tmp_path / "results" / "tables.md").read_text().splitlines()


def test_steps_to_a_fixed_validation_loss_uses_the_loss_both_tokenizers_reach():
    from lerobot_histat.suite.report import mean_curve, steps_to

    histat = [{"validation_curve": [{"step": 250, "l1": 0.36}, {"step": 500, "l1": 0.30}]},
              {"validation_curve": [{"step": 250, "l1": 0.34}, {"step": 500, "l1": 0.28}]}]
    lipvq = [{"validation_curve": [{"step": 250, "l1": 0.50}, {"step": 500, "l1": 0.35}]}, {}]
    h, lv = mean_curve(histat), mean_curve(lipvq)
    assert h == [(250, pytest.approx(0.35)), (500, pytest.approx(0.29))] and lv == [(250, 0.5), (500, 0.35)]
    threshold = max(h[-1][1], lv[-1][1])
    assert threshold == 0.35 and steps_to(h, threshold) == 250 and steps_to(lv, threshold) == 500
    assert mean_curve([{}]) == [] and steps_to(h, 0.1) is None


def test_pairwise_differences_are_holm_corrected_per_column_and_skip_cells_not_run():
    from lerobot_histat.suite.report import pairwise_differences

    def row(name, k, n=50, column="task"):
        return {"configuration": name, "task": "PickCube", "column": column, "successes": k, "episodes": n}

    # each of the three pairs against D has p = 0.027: below 0.05 alone, not after Holm over six pairs
    near = pairwise_differences([row("A", 50), row("B", 50), row("C", 50), row("D", 44), {"configuration": "E",
                                 "task": "PickCube", "column": "task"}])
    assert "- PickCube: 0 of 6 pairs differ at 0.05 after Holm: none; closest of the rest: A 50/50 vs D 44/50" in near
    # a configuration that never succeeds differs from one that always does, column by column
    far = pairwise_differences([row("A", 50, column="trained pairs"), row("Z", 0, column="trained pairs"),
                                row("A", 25, column="held-out pairs"), row("Z", 24, column="held-out pairs")])
    assert "- PickCube trained pairs: 1 of 1 pairs differ at 0.05 after Holm: A vs Z (p = 2e-29)." in far
    assert "- PickCube held-out pairs: 0 of 1 pairs differ" in far
    assert pairwise_differences([{"configuration": "E", "task": "PickCube", "column": "task"}]) == ""


def test_seed_ranges_are_disjoint_and_refuse_to_spill():
    from lerobot_histat.envs.families.cube_to_zone import CUBE_TO_ZONE
    from lerobot_histat.seeds import SEEDS, SPAN, first_seed, purpose_of, seeds

    starts = sorted(SEEDS.values())
    assert all(b - a >= SPAN for a, b in zip(starts, starts[1:]))
    assert seeds("test", 3) == [200000, 200001, 200002] and purpose_of(200002) == "test"
    assert purpose_of(first_seed("validation") + SPAN - 1) == "validation"
    with pytest.raises(ValueError, match="do not fit"):
        seeds("validation", 10, offset=SPAN - 5)
    with pytest.raises(ValueError, match="in no range"):
        purpose_of(-1)
    with pytest.raises(ValueError, match="unknown seed range"):
        first_seed("training")
    # the in-context family reads the same ranges
    assert CUBE_TO_ZONE.seeds["test"] == first_seed("test")
    assert CUBE_TO_ZONE.seeds["prompt_demos"] == first_seed("prompts")


def test_act_search_runs_one_seed_on_validation_seeds_and_reuses_a_finished_identical_training(tmp_path):
    from lerobot_histat.suite.plan import ACT_SEARCH_CHUNKING, ACT_SEARCH_LRS
    from lerobot_histat.suite.runner import Suite

    cpu = get_profile("cpu")
    search = plan(cpu, ["act_search"])
    assert len(search) == len(ACT_SEARCH_LRS) * len(ACT_SEARCH_CHUNKING)
    assert {r.train_seed for r in search} == {cpu.train_seeds[0]} and {r.eval_seeds for r in search} == {"validation"}
    assert all(r.run_id.endswith("__validation") for r in search)
    # each grid point's chunking replaces the profile's, its lr is passed to both of ACT's lrs
    point = next(r for r in search if "lr 0.0003, chunk 10" in r.config.name)
    args = point.train_args()
    assert "--policy.chunk_size=10" in args and "--policy.chunk_size=30" not in args
    assert "--policy.optimizer_lr=0.0003" in args and "--policy.optimizer_lr_backbone=0.0003" in args
    # the grid point at LeRobot's setting trains as the main table's ACT does: one training, two run ids
    (main_act,) = [r for r in plan(cpu, ["main"], ["PickCube"]) if r.config.policy_type == "act" and r.train_seed == 1]
    twin = next(r for r in search if r.training_id == main_act.training_id)
    assert twin.run_id != main_act.run_id and main_act.run_id == main_act.training_id
    assert len({r.training_id for r in search}) == len(search)

    suite = Suite(tmp_path / "work", tmp_path / "results")
    assert suite._finished_twin(twin) is None
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    suite.runs_dir.mkdir(parents=True)
    (suite.runs_dir / f"{main_act.run_id}.json").write_text(json.dumps({"run_id": main_act.run_id,
                                                                          "checkpoint": str(ckpt)}))
    assert suite._finished_twin(twin)["run_id"] == main_act.run_id
    assert suite._finished_twin(main_act) is None  # a run is not its own twin
    ckpt.rmdir()
    assert suite._finished_twin(twin) is None  # its checkpoint is gone: train again

    seen = []
    suite._eval_cell = lambda base, cells, n, p, out: seen.append(cells) or {}
    suite._evaluate(twin, ckpt, {}, tmp_path / "w")
    suite._evaluate(main_act, ckpt, {}, tmp_path / "w")
    from lerobot_histat.seeds import first_seed
    assert seen == [[(None, first_seed("validation"))], [(None, first_seed("test"))]]
