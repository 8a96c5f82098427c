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
    # commands as a user types them: the console scripts by name (paths outside the repo stay absolute)
    assert histat["train_command"][0] == "lerobot-train" and "--seed=1" in histat["train_command"]
    assert col["commands"][0][0] == "lerobot-eval"
    # evaluated by lerobot-eval on the test range of lerobot_histat.seeds, and the JSON says so
    from lerobot_histat.seeds import first_seed

    assert any(a == f"--seed={first_seed('test')}" for a in col["commands"][0]) and first_seed("test") == 300_000
    assert histat["format"] == 2 and histat["eval_seed_range"] == "test"
    # re-analysable: each episode's seed, success and length (lengths from the env's episode log)
    (ep,) = col["per_episode"]
    assert ep["seed"] == first_seed("test") and ep["success"] == bool(col["successes"])
    assert 0 < ep["length"] <= 100 and (ep["success"] or ep["length"] == 100)  # PickCube's step limit: 100
    assert isinstance(ep["sum_reward"], float)
    # the code and the data it trained on
    assert len(histat["git"]["commit"]) == 40 and isinstance(histat["git"]["dirty"], bool)
    data = histat["train_data"]
    assert data["episodes"] == 2 and data["frames"] > 0 and len(data["sha256"]) == 64
    assert data["repo_id"] == "local/suite_PickCube_train" and "validation_data" in histat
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
    assert act["train_data"] == histat["train_data"]  # the same recording, fingerprinted once
    assert [e["seed"] for e in act["columns"]["task"]["per_episode"]] == [first_seed("test")]

    md = (tmp_path / "results" / "tables.md").read_text()
    assert "| ICRT + HiST-AT | " in md and "| LeRobot ACT | " in md
    assert "| ICRT + MLP | not run |" in md
    assert "- PickCube: 0 of 1 pairs differ at 0.05 after Holm: none; closest of the rest: ICRT + HiST-AT" in md
    # the paired test: both runs played the same scene with the same training seed
    assert "Paired differences (exact McNemar test" in md
    assert "- PickCube: 0 of 1 pairs differ at 0.05 after Holm: none; closest of the rest: ICRT + HiST-AT vs " \
           "LeRobot ACT (" in md and "discordant of 1 shared, p = 1)" in md
    assert "Sample size: to detect a 6-point gap" in md and "test_2026" not in md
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
    from lerobot_histat.seeds import RETIRED, SEEDS, SPAN, first_seed, purpose_of, range_of, seeds

    starts = sorted(SEEDS.values())
    assert all(b - a >= SPAN for a, b in zip(starts, starts[1:]))
    assert seeds("test", 3) == [300000, 300001, 300002] and purpose_of(300002) == "test"
    # the old test range keeps its seeds classified, under a name that says it is retired
    assert first_seed("test_2026") == 200000 and purpose_of(200099) == "test_2026" and "test_2026" in RETIRED
    assert "tainted for PickCube" in RETIRED["test_2026"] and "200000-200099" in RETIRED["test_2026"]
    assert (first_seed("validation"), first_seed("prompts"), first_seed("expert_checks")) == (100000, 500000, 900000)
    assert range_of([300000, 301000, 350000]) == "test" and range_of([200000]) == "test_2026"
    with pytest.raises(ValueError, match="2 ranges"):
        range_of([200000, 300000])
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


def test_the_act_family_normalises_the_environment_state_and_trains_at_the_profile_recipe():
    """Issue 42: LeRobot ACT's own normalization_mapping has no ENV entry, so observation.environment_state
    reaches it raw. The suite's LeRobot ACT runs (main table and search) pass the mapping with ENV, written as
    on a command line; act_histat's runs rely on act_histat's default, which has it. The ``cpu`` profile's ACT
    recipe (lr 1e-4 for both of ACT's lrs, chunks of 8 with the temporal ensemble, 256 wide) reaches both."""
    import draccus
    from lerobot.configs import NormalizationMode
    from lerobot.policies.act.configuration_act import ACTConfig

    from lerobot_histat.policies.act_histat import ACTHistatConfig
    from lerobot_histat.suite.plan import ACT_NORMALIZATION

    key, value = ACT_NORMALIZATION.split("=", 1)
    parsed = draccus.parse(config_class=ACTConfig, args=[f"--normalization_mapping={value}"])
    assert key == "--policy.normalization_mapping" and "ENV" not in ACTConfig().normalization_mapping
    assert parsed.normalization_mapping == {**ACTConfig().normalization_mapping, "ENV": NormalizationMode.MEAN_STD}
    assert ACTHistatConfig().normalization_mapping == parsed.normalization_mapping

    cpu = get_profile("cpu")
    runs = plan(cpu, ["main", "act", "act_search"], ["PickCube"])
    act = [r for r in runs if r.config.policy_type == "act"]
    histat = [r for r in runs if r.config.policy_type == "act_histat"]
    assert act and histat and len(histat) == 7 * len(cpu.train_seeds)
    assert all(ACT_NORMALIZATION in r.train_args() for r in act)
    assert not any(a.startswith("--policy.normalization_mapping") for r in histat for a in r.train_args())
    for r in [*histat, *(r for r in act if r.eval_seeds == "test")]:
        args = r.train_args()
        for opt in ("--policy.optimizer_lr=0.0001", "--policy.optimizer_lr_backbone=0.0001", "--policy.chunk_size=8",
                    "--policy.n_action_steps=1", "--policy.temporal_ensemble_coeff=0.01", "--policy.dim_model=256",
                    "--policy.dim_feedforward=1024"):
            assert args.count(opt) == 1, (opt, args)
        assert sum(a.startswith("--policy.chunk_size=") for a in args) == 1
    # the tiny profile keeps its own small ACT and chunking (tests/test_suite.py trains it end to end)
    (tiny_act,) = [r for r in plan(get_profile("tiny"), ["main"], ["PickCube"]) if r.config.policy_type == "act"]
    assert "--policy.dim_model=32" in tiny_act.train_args() and "--policy.chunk_size=8" in tiny_act.train_args()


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
    assert args.count("--policy.optimizer_lr=0.0003") == 1 and not any("=0.0001" in a for a in args)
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


def _copy_runs(dst: Path, names: list[str] | None = None) -> list[str]:
    src = Path(__file__).resolve().parents[1] / "results" / "suite" / "cpu" / "runs"
    dst.mkdir(parents=True)
    chosen = sorted(p.name for p in src.glob("*.json")) if names is None else names
    for name in chosen:
        shutil.copy(src / name, dst / name)
    return chosen


def test_report_only_rebuilds_the_cpu_tables_from_committed_run_jsons_without_checkpoints(tmp_path):
    """``--report_only`` on a checkout with the run JSONs only (no checkpoints, no outputs/): the cells are
    those runs' numbers, the old runs read as the retired test range, and the paired test says why it is
    n/a for them; with every committed JSON, every table row of the committed tables.md comes back."""
    from lerobot_histat.suite.cli import main
    from lerobot_histat.suite.report import columns_of, seed_range_of

    cpu = get_profile("cpu")
    main_pick = [r for r in plan(cpu, ["main"], ["PickCube"]) if r.config.name in ("ICRT + HiST-AT", "ICRT + MLP")]
    names = _copy_runs(tmp_path / "few" / "runs", [f"{r.run_id}.json" for r in main_pick])
    runs = {n: json.loads((tmp_path / "few" / "runs" / n).read_text()) for n in names}
    assert len(runs) == 6 and any("eval_seeds" not in d for d in runs.values())  # early JSONs lack it
    assert {seed_range_of(d) for d in runs.values()} == {"test_2026"}
    args = ["--profile", "cpu", "--tables", "main", "--tasks", "PickCube", "--report_only",
            "--work_dir", str(tmp_path / "work")]
    assert main([*args, "--results_dir", str(tmp_path / "few")]) == 0
    assert not (tmp_path / "work").exists()
    md = (tmp_path / "few" / "tables.md").read_text()
    for config in ("ICRT + HiST-AT", "ICRT + MLP"):
        mine = [runs[f"{r.run_id}.json"]["columns"]["task"] for r in main_pick if r.config.name == config]
        k, n = sum(c["successes"] for c in mine), sum(c["episodes"] for c in mine)
        per_seed = ", ".join(f"{100 * c['rate']:.0f}" for c in mine)
        row = next(ln for ln in md.splitlines() if ln.startswith(f"| {config} | "))
        others = sum(len(columns_of(t)) for t in TABLES["main"][2]) - 1  # every column but PickCube's, not run
        assert row.startswith(f"| {config} | {100 * k / n:.1f}% (") and row.endswith(f"[{per_seed}] |" + " not run |" * others)
    assert "| ICRT + Bin | not run |" in md
    assert "50 test_2026 episodes per seed and column" in md and "tainted for PickCube" in md
    assert "- PickCube: n/a (no per-episode outcomes)." in md
    assert "- PickCube: 0 of 1 pairs differ" in md or "- PickCube: 1 of 1 pairs differ" in md  # Fisher's line
    assert "Sample size: to detect a 6-point gap" in md

    # every committed JSON: the committed tables come back row for row (the header names machine and time)
    _copy_runs(tmp_path / "all" / "runs")
    assert main(["--profile", "cpu", "--report_only", "--work_dir", str(tmp_path / "work"),
                 "--results_dir", str(tmp_path / "all")]) == 0
    committed = (Path(__file__).resolve().parents[1] / "results/suite/cpu/tables.md").read_text().splitlines()
    again = set((tmp_path / "all" / "tables.md").read_text().splitlines())
    missing = [ln for ln in committed if ln not in again and not ln.startswith("Machine: ")]
    assert not missing, f"regenerate results/suite/cpu/tables.* with --report_only; differing lines: {missing[:3]}"


def _outcome_row(name, outcomes, column="task"):
    k = sum(outcomes.values())
    return {"configuration": name, "task": "PickCube", "column": column, "successes": k, "episodes": len(outcomes),
            "outcomes": outcomes}


def test_mcnemar_pairs_shared_episodes_and_says_na_without_per_episode_outcomes():
    from lerobot_histat.suite.report import mcnemar, paired_differences

    keys = [(s, None, 300000 + i) for s in (1, 2) for i in range(20)]
    a = {k: True for k in keys}
    b = {k: i >= 12 for i, k in enumerate(keys)}  # B fails 12 scenes A solves, never the reverse
    c = {k: i % 2 == 0 for i, k in enumerate(keys)}
    assert mcnemar(a, b) == (12, 0, 40, pytest.approx(2 * 0.5 ** 12))
    assert mcnemar(a, {**a}) == (0, 0, 40, 1.0)
    # only shared episodes count: B without training seed 2 pairs on 20 episodes
    assert mcnemar(a, {k: v for k, v in b.items() if k[0] == 1})[2] == 20
    text = paired_differences([_outcome_row("A", a), _outcome_row("B", b), _outcome_row("C", c),
                               {"configuration": "old", "task": "PickCube", "column": "task", "successes": 3,
                                "episodes": 40, "outcomes": None}])
    assert "exact McNemar test" in text
    line = next(ln for ln in text.splitlines() if ln.startswith("- PickCube:"))
    assert line.startswith("- PickCube: 2 of 3 pairs differ at 0.05 after Holm: A vs C (20:0 discordant of 40 shared")
    assert "; A vs B (12:0 discordant of 40 shared, p = 0.00049); closest of the rest: B vs C (14:6" in line
    assert "3 pairs n/a (no per-episode outcomes)" in line
    old = {"configuration": "old", "task": "PickCube", "column": "task", "successes": 3, "episodes": 40}
    assert "- PickCube: n/a (no per-episode outcomes)." in paired_differences([old, {**old, "configuration": "x"}])
    far = {(1, None, 200000 + i): True for i in range(5)}  # another seed range: nothing shared
    assert "n/a (no shared episodes)" in paired_differences([_outcome_row("A", a), _outcome_row("D", far)])


def test_sample_size_for_a_six_point_gap_follows_the_two_proportion_formula():
    from lerobot_histat.suite.report import episodes_per_arm, sample_size_line

    # p = 50% vs 44%: 1085 per arm in the usual tables (normal approximation, pooled null variance)
    assert 1080 <= episodes_per_arm(0.5) <= 1090
    assert episodes_per_arm(0.9) < episodes_per_arm(0.7) < episodes_per_arm(0.5)
    assert episodes_per_arm(0.3) == episodes_per_arm(0.7)  # the gap goes towards 50% on either side
    assert episodes_per_arm(0.0) == episodes_per_arm(1.0) > 50
    line = sample_size_line([_outcome_row("A", {(1, None, i): i < 25 for i in range(50)}),
                             _outcome_row("B", {(1, None, i): i < 25 for i in range(50)})])
    assert line.count("\n") == 1 and f"PickCube at 50.0%: {episodes_per_arm(0.5)} (a cell has up to 50)" in line


def test_envs_log_each_seeded_episode_and_the_suite_joins_it_with_eval_info(tmp_path, monkeypatch):
    """The per-episode lengths lerobot-eval does not keep: our envs' log, joined by seed with eval_info.json."""
    from types import SimpleNamespace

    import gymnasium as gym
    import numpy as np

    from lerobot_histat.envs.base import EPISODE_LOG_ENV, SimEnv
    from lerobot_histat.suite.lerobot_cli import eval_episodes

    class Toy(SimEnv):
        def __init__(self):
            cfg = SimpleNamespace(task="Toy-v0", fps=10, episode_length=5, terminate_on_success=True,
                                  image_keys=[], image_shape=(1, 1, 3))
            super().__init__(cfg, "toy", None, 1, 1, gym.spaces.Box(-1, 1, (1,), np.float32))
            self.succeed_at = 0

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self._start_episode()
            return {}, {}

        def step(self, action):
            terminated, truncated = self._end_of_step(self._elapsed + 1 == self.succeed_at)
            return {}, 0.0, terminated, truncated, {}

    log = tmp_path / "eval.episodes.jsonl"
    monkeypatch.setenv(EPISODE_LOG_ENV, str(log))
    env = Toy()
    for seed, succeed_at in ((300000, 3), (300001, 0), (None, 2)):  # success at step 3; the step limit; unseeded
        env.succeed_at = succeed_at
        env.reset(seed=seed)
        while not any(env.step(None)[2:4]):
            pass
    lines = [json.loads(ln) for ln in log.read_text().splitlines()]
    assert lines == [{"seed": 300000, "success": True, "length": 3, "task": "Toy-v0"},
                     {"seed": 300001, "success": False, "length": 5, "task": "Toy-v0"}]

    out = tmp_path / "eval"
    out.mkdir()
    (out / "eval_info.json").write_text(json.dumps({
        "per_task": [{"task_group": "toy", "task_id": 0,
                      "metrics": {"successes": [True, False, False], "sum_rewards": [1.0, 0.5, 0.0]}}],
        "overall": {"n_episodes": 3, "eval_s": 1.0}}))
    assert eval_episodes(out, 300000, log, "Toy-v0") == [
        {"task": "Toy-v0", "seed": 300000, "success": True, "length": 3, "sum_reward": 1.0},
        {"task": "Toy-v0", "seed": 300001, "success": False, "length": 5, "sum_reward": 0.5},
        {"task": "Toy-v0", "seed": 300002, "success": False, "length": None, "sum_reward": 0.0}]  # not in the log


def test_commands_and_paths_are_recorded_relative_to_the_repo_with_its_git_state():
    from lerobot_histat.suite.provenance import git_state, portable_command, repo_path, repo_root

    root = repo_root()
    assert (root / "pyproject.toml").is_file()
    cmd = [str(root / ".venv/bin/lerobot-train"), f"--dataset.root={root}/outputs/suite/cpu/data/PickCube/train",
           "--dataset.repo_id=local/suite_PickCube_train", f"--output_dir={root}/outputs/x", "/elsewhere/ckpt",
           "--seed=1", "/other/venv/bin/lerobot-eval"]
    assert portable_command(cmd) == [
        "lerobot-train", "--dataset.root=outputs/suite/cpu/data/PickCube/train",
        "--dataset.repo_id=local/suite_PickCube_train", "--output_dir=outputs/x", "/elsewhere/ckpt", "--seed=1",
        "/other/venv/bin/lerobot-eval"]
    assert portable_command(portable_command(cmd)) == portable_command(cmd)  # idempotent (old JSONs again)
    assert repo_path("outputs/x") == root / "outputs/x" and repo_path("/elsewhere/ckpt") == Path("/elsewhere/ckpt")
    state = git_state()
    assert len(state["commit"]) == 40 and isinstance(state["dirty"], bool) and len(state["changed"]) <= 20
    assert not any(c.startswith("results/") for c in state["changed"])


def test_a_run_on_the_retired_test_range_is_evaluated_again_and_the_report_never_pools_two_ranges(tmp_path):
    from lerobot_histat.suite.report import cell, seed_range_of
    from lerobot_histat.suite.runner import Suite

    cpu = get_profile("cpu")
    s1, s2, _ = [r for r in plan(cpu, ["main"], ["PickCube"]) if r.config.name == "ICRT + HiST-AT"]
    suite = Suite(tmp_path / "work", tmp_path / "results")
    ckpt = tmp_path / "work" / "runs" / s1.run_id / "train" / "checkpoints" / "last" / "pretrained_model"
    ckpt.mkdir(parents=True)
    old = {"run_id": s1.run_id, "table_config": "ICRT + HiST-AT", "train_seed": 1, "checkpoint": str(ckpt),
           "train_command": ["/somewhere/.venv/bin/lerobot-train", "--seed=1"], "train_wall_s": 10.0,
           "columns": {"task": {"successes": 40, "episodes": 50, "rate": 0.8, "eval_s": 1.0,
                                "commands": [["lerobot-eval", "--seed=200000"]]}}}
    suite.runs_dir.mkdir(parents=True)
    suite.result_path(s1).write_text(json.dumps(old))
    assert seed_range_of(old) == "test_2026" and not suite.is_done(s1)

    seen = []
    fresh = {"task": {"successes": 30, "episodes": 50, "rate": 0.6, "eval_s": 1.0, "commands": [],
                      "per_episode": [{"task": None, "seed": 300000 + i, "success": i < 30, "length": 9,
                                       "sum_reward": 0.0} for i in range(50)]}}
    suite._evaluate = lambda run, ck, data, work: seen.append(ck) or fresh
    suite.data = lambda task, profile: {"root": tmp_path / "data", "repo_id": "local/x", "val_root": tmp_path / "v",
                                        "val_repo_id": "local/v"}
    suite.fingerprint = lambda root, repo_id: {"repo_id": repo_id, "episodes": 2, "sha256": "0" * 64}
    new = suite.execute(s1)
    assert seen == [ckpt]  # its own checkpoint, evaluated again: no training
    assert new["eval_seed_range"] == "test" and new["training_of"] == s1.run_id and new["columns"] == fresh
    assert new["train_command"] == ["lerobot-train", "--seed=1"] and new["format"] == 2 and "git" in new
    assert suite.is_done(s1) and ckpt.is_dir()
    retired = json.loads(suite.retired_path(s1, "test_2026").read_text())
    assert retired == old

    # a cell pools one range: seed 1 on the current range, seed 2 still on the retired one
    results = {s1.run_id: new, s2.run_id: old}
    c = cell([s1, s2], results, "task")
    assert (c["successes"], c["episodes"], c["seed_range"], c["not_pooled"]) == (30, 50, "test", {"test_2026": 1})
    assert len(c["outcomes"]) == 50
    only_old = cell([s2], {s2.run_id: old}, "task")
    assert only_old["seed_range"] == "test_2026" and only_old["outcomes"] is None


def test_maniskill_tasks_record_and_evaluate_with_the_profiles_pinned_physics_and_robosuite_without(tmp_path,
                                                                                                    monkeypatch):
    """``--env.sim_backend`` (the profile's, ``physx_cpu``) reaches the recorder and lerobot-eval of every
    maniskill task, so a GPU machine simulates as the CPU results did; robosuite, which has no such option,
    never gets it. No simulator runs: the commands are captured."""
    import dataclasses

    from lerobot_histat.envs.maniskill import SIM_BACKENDS
    from lerobot_histat.suite import runner
    from lerobot_histat.suite.plan import LEROBOT_ACT, TASKS, Run
    from lerobot_histat.suite.runner import Suite

    assert {p: get_profile(p).sim_backend for p in ("tiny", "cpu", "gpu")} == dict.fromkeys(("tiny", "cpu", "gpu"),
                                                                                             "physx_cpu")
    assert "physx_cpu" in SIM_BACKENDS
    assert {t: TASKS[t].env_type for t in ("PickCube", "PushCube", "StackCube", "CubeToZone", "Lift-UR5e")} == {
        "PickCube": "maniskill", "PushCube": "maniskill", "StackCube": "maniskill", "CubeToZone": "maniskill",
        "Lift-UR5e": "robosuite"}
    recorded = []
    monkeypatch.setattr(runner, "run_logged", lambda cmd, log, threads=None, extra_env=None: recorded.append(cmd) or 1.0)
    gpu = get_profile("gpu")
    for profile, want in ((gpu, "--env.sim_backend=physx_cpu"),
                          (dataclasses.replace(gpu, sim_backend="physx_cuda"), "--env.sim_backend=physx_cuda"),
                          (dataclasses.replace(gpu, sim_backend=None), None)):
        for task in ("PickCube", "PushCube", "StackCube", "CubeToZone", "Lift-UR5e"):
            recorded.clear()
            suite = Suite(tmp_path / f"work_{profile.sim_backend}", tmp_path / "results")
            data = suite.data(task, profile)
            assert recorded and all(Path(c[0]).name == "lerobot-histat-record" for c in recorded)
            bases = []
            suite._eval_cell = lambda base, cells, n, p, out: bases.append(base) or {}
            suite._evaluate(Run(LEROBOT_ACT, task, 1, profile), tmp_path / "ckpt",
                            {**data, "prompt_root": "p", "prompt_repo_id": "local/p"}, tmp_path / "w")
            assert bases and all(Path(b[0]).name == "lerobot-eval" for b in bases)
            for cmd in [*recorded, *bases]:
                backends = [a for a in cmd if a.startswith("--env.sim_backend=")]
                expect = [want] if want and task != "Lift-UR5e" else []
                assert backends == expect, (task, profile.sim_backend, cmd)
    # each task records into its own dataset (StackCube's 14 environment_state values never meet the others' 10)
    roots = {t: Suite(tmp_path / "work_physx_cpu", tmp_path / "results").data(t, gpu)["root"]
             for t in ("PickCube", "PushCube", "StackCube")}
    assert len(set(roots.values())) == 3 and all(r.parent.name == t for t, r in roots.items())


def test_the_papers_three_maniskill_tasks_are_columns_of_the_main_and_act_tables(capsys, tmp_path):
    from lerobot_histat.suite.cli import main

    assert TABLES["main"][2] == ("PickCube", "PushCube", "StackCube", "CubeToZone")
    assert TABLES["act"][2] == ("PickCube", "PushCube", "StackCube")
    cpu = get_profile("cpu")
    for task in ("PushCube", "StackCube"):
        runs = plan(cpu, ["main", "act"], [task])
        assert len(runs) == (len(TABLES["main"][1]) + len(TABLES["act"][1]) - 1) * len(cpu.train_seeds)  # ACT shared
        assert all(r.run_id.startswith(f"{task}__") and r.steps == cpu.steps for r in runs)
    # the gpu profile plans (no GPU needed to plan), and the cpu plan lists the new runs as to do
    assert main(["--profile", "gpu", "--dry_run", "--work_dir", str(tmp_path / "w"),
                 "--results_dir", str(tmp_path / "r")]) == 0
    out = capsys.readouterr().out
    assert "PushCube__icrt_histat-histat__" in out and "StackCube__act_histat-histat__" in out
    committed = Path(__file__).resolve().parents[1] / "results" / "suite" / "cpu"
    assert main(["--profile", "cpu", "--dry_run", "--work_dir", str(tmp_path / "w"),
                 "--results_dir", str(committed)]) == 0
    lines = capsys.readouterr().out.splitlines()
    new = [ln for ln in lines if ln.lstrip().startswith("[") and ("PushCube__" in ln or "StackCube__" in ln)]
    assert len(new) == 2 * len(plan(cpu, ["main", "act"], ["PushCube"])) and all(ln.startswith("  [ ] ") for ln in new)
    assert not (tmp_path / "w").exists()


def test_waiting_runs_and_failures_of_the_parallel_scheduler():
    """A run training as an earlier one does (the act_search point at the profile's ACT recipe) starts only
    after that one ended; the data is recorded before any run; a failing run does not stop the others."""
    import threading
    import time

    from lerobot_histat.suite.parallel import execute_parallel, waits_for

    cpu = get_profile("cpu")
    runs = plan(cpu, ["main", "act_search"], ["PickCube"])
    deps = waits_for(runs)
    (main_act,) = [r for r in runs if r.config.name == "LeRobot ACT" and r.train_seed == 1]
    assert list(deps.values()) == [main_act.run_id] and list(deps)[0].endswith("__validation")
    twin = list(deps)[0]
    broken = runs[1].run_id

    class FakeSuite:
        def __init__(self):
            self.log, self.lock = [], threading.Lock()

        def data(self, task, profile):
            self.log.append(("data", task))

        def execute(self, run):
            with self.lock:
                self.log.append(("start", run.run_id))
            time.sleep(0.02)
            with self.lock:
                self.log.append(("end", run.run_id))
            if run.run_id == broken:
                raise RuntimeError("lerobot-train failed")
            return {"columns": {}}

    suite, finished = FakeSuite(), []
    failures = execute_parallel(suite, runs, 4, on_done=lambda run, res, s: finished.append(run.run_id))
    assert failures == [broken] and sorted(finished) == sorted(r.run_id for r in runs if r.run_id != broken)
    assert suite.log[0] == ("data", "PickCube") and suite.log.count(("data", "PickCube")) == 1
    assert suite.log.index(("start", twin)) > suite.log.index(("end", main_act.run_id))
    with pytest.raises(ValueError, match="--parallel"):
        execute_parallel(suite, runs, 0)


def test_parallel_suite_overlaps_runs_records_once_first_and_writes_every_json(tmp_path, monkeypatch, capsys):
    """``--parallel 3`` through the real runner with lerobot-train, lerobot-eval and the recorder faked (no
    training): the data is recorded once before any training starts, trainings overlap (never more than 3),
    every run writes its JSON (atomically: no temporary file is left) and its own logs, and a rerun has
    nothing left to do."""
    import shlex
    import threading
    import time

    from lerobot_histat.suite import runner
    from lerobot_histat.suite.cli import main
    from lerobot_histat.suite.runner import Suite

    lock, events, active = threading.Lock(), [], {"now": 0, "max": 0}

    def fake_run_logged(cmd, log, threads=None, extra_env=None):
        name, t0 = Path(cmd[0]).name, time.perf_counter()
        opts = dict(a[2:].split("=", 1) for a in cmd[1:] if a.startswith("--") and "=" in a)
        if name == "lerobot-train":
            with lock:
                active["now"] += 1
                active["max"] = max(active["max"], active["now"])
            time.sleep(0.3)
            model = Path(opts["output_dir"]) / "checkpoints" / "last" / "pretrained_model"
            model.mkdir(parents=True)
            (model / "model.safetensors").write_bytes(b"0")
            (model / "config.json").write_text("{}")
            with lock:
                active["now"] -= 1
        elif name == "lerobot-eval":
            n, out = int(opts["eval.n_episodes"]), Path(opts["output_dir"])
            out.mkdir(parents=True)
            (out / "eval_info.json").write_text(json.dumps({
                "per_task": [{"metrics": {"successes": [True] * n, "sum_rewards": [1.0] * n}}],
                "overall": {"n_episodes": n, "eval_s": 0.01}}))
        else:
            assert name == "lerobot-histat-record"
            Path(opts["root"]).mkdir(parents=True)
            time.sleep(0.1)
        log.parent.mkdir(parents=True, exist_ok=True)
        log.write_text(f"$ {shlex.join(cmd)}\n")
        with lock:
            events.append((name, t0, time.perf_counter(), log))
        return time.perf_counter() - t0

    monkeypatch.setattr(runner, "run_logged", fake_run_logged)
    monkeypatch.setattr(Suite, "fingerprint", lambda self, root, repo_id: {"repo_id": repo_id, "episodes": 2,
                                                                         "frames": 60, "sha256": "0" * 64})
    monkeypatch.setattr(Suite, "smoothness", lambda self, run: None)
    monkeypatch.setattr(Suite, "_convergence", lambda self, p, train_dir, last, data: [{"step": 4, "l1": 0.5}])
    args = ["--profile", "tiny", "--tables", "main", "--tasks", "PickCube", "--parallel", "3",
            "--work_dir", str(tmp_path / "work"), "--results_dir", str(tmp_path / "results")]
    assert main(args) == 0
    runs = plan(get_profile("tiny"), ["main"], ["PickCube"])
    assert len(runs) == 9
    for r in runs:
        result = json.loads((tmp_path / "results" / "runs" / f"{r.run_id}.json").read_text())
        assert result["run_id"] == r.run_id and result["columns"]["task"]["episodes"] == 1
    assert not list((tmp_path / "results").rglob("*.tmp"))
    records = [e for e in events if e[0] == "lerobot-histat-record"]
    trains = [e for e in events if e[0] == "lerobot-train"]
    assert len(records) == 2 and len({e[3] for e in records}) == 2  # PickCube's train and validation data, once
    assert max(e[2] for e in records) <= min(e[1] for e in trains)
    assert len(trains) == 9 and 2 <= active["max"] <= 3
    assert sorted(e[3] for e in trains) == sorted(tmp_path / "work" / "runs" / r.run_id / "train.log" for r in runs)
    assert len({e[3] for e in events if e[0] == "lerobot-eval"}) == 9  # every run its own eval log
    capsys.readouterr()
    assert main(args) == 0
    assert "9 done or filtered out, 0 to do" in capsys.readouterr().out and len(events) == 2 + 9 + 9
