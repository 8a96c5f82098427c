"""benchmarks/policy_compare.py without training anything: its arithmetic, its log parsing, the commands
it builds (--dry-run), the reuse of finished runs and the report. A real run is minutes of lerobot-train
and ManiSkill start-up per policy: not in the default suite."""

from __future__ import annotations

import json
import re
import shlex
from dataclasses import asdict
from pathlib import Path

import pytest

from benchmarks import policy_compare as pc
from lerobot_histat.bench import compare_report, compare_runs
from lerobot_histat.bench.machine import machine_info
from lerobot_histat.metrics.stats import wilson
from lerobot_histat.seeds import first_seed

REPO_ID = "local/pc_test"

# lerobot-train's output as it lands in the log file: tqdm's bar, then the INFO line after it on the same
# line, windows of 10 steps; the first window carries the start-up (dataloader workers spawning).
CANNED_LOG = (
    "INFO 2026-01-01 10:00:00 ot_train.py:560 Start offline training on a fixed dataset\n"
    "Training:  25%|##5       | 10/40 [00:09<00:27, 1.1step/s]\rTraining:  25%|##5 | 10/40 "
    "INFO 2026-01-01 10:00:09 ot_train.py:641 step:10 smpl:160 ep:8 epch:0.50 loss:1.203 grdn:3.1 "
    "lr:1.0e-04 updt_s:0.400 data_s:0.500 smp/s:18 l1_loss:0.9\n"
    "INFO 2026-01-01 10:00:12 ot_train.py:641 step:20 smpl:320 ep:16 epch:1.00 loss:0.903 grdn:2.0 "
    "lr:1.0e-04 updt_s:0.240 data_s:0.010 smp/s:64\n"
    "\rTraining:  75%|#######5  | 30/40 [00:14<00:03]INFO 2026-01-01 10:00:14 ot_train.py:641 step:30 "
    "smpl:480 ep:24 epch:1.50 loss:0.801 grdn:1.9 lr:1.0e-04 updt_s:0.260 data_s:0.010 smp/s:59\n"
    "INFO 2026-01-01 10:00:17 ot_train.py:641 step:40 smpl:640 ep:32 epch:2.00 loss:0.700 grdn:1.5 "
    "lr:1.0e-04 updt_s:0.220 data_s:0.010 smp/s:69\n"
    "INFO 2026-01-01 10:00:18 ot_train.py:700 End of training\n"
)


@pytest.fixture
def dataset(tmp_path):
    """What parse_args checks: a LeRobotDataset root has meta/info.json (--dry-run reads nothing else)."""
    root = tmp_path / "data"
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text("{}")
    return root


@pytest.fixture
def icrt_args(tmp_path):
    """An args file of our own, so the tests do not depend on the demo's defaults of the day."""
    path = tmp_path / "icrt.args"
    path.write_text("# a demo config\n--policy.type=icrt_histat\n--policy.tokenizer.type=histat\n"
                    "--policy.d_model=128\n--policy.device=cpu\n--policy.optimizer_lr=5e-4\n--batch_size=8\n"
                    "--steps=3000\n--log_freq=100\n")
    return path


def _dry_run(capsys, *argv) -> dict[str, list[list[str]]]:
    """{block name: its commands, split} from --dry-run's "# name" blocks."""
    assert pc.main([*argv, "--dry-run"]) is None
    blocks: dict[str, list[list[str]]] = {}
    name = None
    for line in capsys.readouterr().out.splitlines():
        if line.startswith("# "):
            name = line[2:]
            blocks[name] = []
        elif line.strip():
            blocks[name].append(shlex.split(line))
    return blocks


def _opt(cmd: list[str], key: str) -> str | None:
    values = [a.split("=", 1)[1] for a in cmd if a.split("=", 1)[0] == key]
    assert len(values) <= 1, f"{key} appears {len(values)} times in {cmd}"
    return values[0] if values else None


def test_wilson_interval_numbers():
    lo, hi = wilson(3, 50)
    assert (round(lo, 3), round(hi, 3)) == (0.021, 0.162)  # the demo's 3/50 -> 2-16%
    lo, hi = wilson(25, 50)
    assert (round(lo, 3), round(hi, 3)) == (0.366, 0.634)
    assert wilson(0, 10)[0] == 0.0 and round(wilson(0, 10)[1], 3) == 0.278
    assert wilson(10, 10)[1] == 1.0
    assert wilson(0, 0) == (0.0, 1.0)  # no episodes: nothing known


def test_log_parsing_skips_the_warm_up_window_and_budget_gives_steps():
    windows = compare_runs.parse_train_log(CANNED_LOG)
    assert [w["step"] for w in windows] == [10, 20, 30, 40]
    assert windows[0] == {"step": 10, "updt_s": 0.4, "data_s": 0.5}
    updt, data, total = compare_runs.sec_per_step(windows)  # windows 2-4 only
    assert updt == pytest.approx(0.24) and data == pytest.approx(0.01) and total == pytest.approx(0.25)
    assert compare_runs.budget_steps(30, total) == 7200  # 30 min / 0.25 s
    assert compare_runs.budget_steps(0.5, 0.7) == 43  # round(30 / 0.7) = round(42.86)
    assert compare_runs.budget_steps(0.001, 10.0) == 1  # never zero steps
    big = compare_runs.parse_train_log("step:2K smpl:32K ep:1 epch:3.0 loss:0.1 updt_s:0.300 data_s:0.001")
    assert big[0]["step"] == 2000  # format_big_number's "2K"
    with pytest.raises(ValueError, match="raise --calibration_steps"):
        compare_runs.sec_per_step(windows[:1])
    with pytest.raises(ValueError, match="must be > 0"):
        compare_runs.budget_steps(10, 0.0)


def test_dry_run_gives_each_policy_its_own_settings_and_every_lr(dataset, icrt_args, tmp_path, capsys):
    lrs = ["0.0001", "0.0003", "0.001"]
    blocks = _dry_run(capsys, "--root", str(dataset), "--repo_id", REPO_ID, "--policies",
                      "icrt_histat,bc_transformer,act,act_histat", "--lrs", ",".join(lrs), "--steps", "5",
                      "--icrt_args_file", str(icrt_args), "--work_dir", str(tmp_path / "work"),
                      "--common_args=--policy.optimizer_weight_decay=0.001",
                      "--act_args=--policy.chunk_size=20")
    assert len(blocks) == 4 * 3  # one run per lr per policy, no calibration with --steps
    for name, cmds in blocks.items():
        policy = name.rsplit("_lr", 1)[0]
        train, ev = cmds
        assert train[0].endswith("lerobot-train") and ev[0].endswith("lerobot-eval")
        assert _opt(train, "--policy.type") == pc.POLICY_TYPE[policy]
        assert _opt(train, "--steps") == _opt(train, "--save_freq") == "5"
        assert _opt(train, "--batch_size") == "8"  # the args file's batch, for every policy
        assert _opt(train, "--policy.optimizer_weight_decay") == "0.001"  # --common_args: everyone
        assert _opt(train, "--dataset.root") == str(dataset) and _opt(train, "--seed") == "1000"
        assert _opt(train, "--policy.optimizer_lr") == name.rsplit("_lr", 1)[1]  # the sweep, not the file's
        ckpt = Path(_opt(train, "--output_dir")) / "checkpoints/last/pretrained_model"
        assert _opt(ev, "--policy.path") == str(ckpt)
        assert (_opt(ev, "--seed"), _opt(ev, "--eval.n_episodes")) == ("100000", "50")
        assert (_opt(ev, "--env.type"), _opt(ev, "--env.task"), _opt(ev, "--env.obs_type")) == (
            "maniskill", "PickCube-v1", "state")
        if policy in ("icrt_histat", "bc_transformer"):
            assert _opt(train, "--policy.d_model") == "128" and _opt(train, "--policy.chunk_size") is None
            assert _opt(train, "--policy.use_prompt") == ("false" if policy == "bc_transformer" else None)
        else:
            # --act_args reaches act only
            assert _opt(train, "--policy.chunk_size") == ("20" if policy == "act" else "30")
            assert _opt(train, "--policy.n_action_steps") == "10" and _opt(train, "--policy.d_model") is None
        assert _opt(train, "--policy.tokenizer.type") == (None if policy == "act" else "histat")
    assert sorted(n for n in blocks if n.startswith("act_histat_")) == [f"act_histat_lr{x}" for x in lrs]


def test_train_minutes_calibrates_each_policy_then_trains_its_budget(dataset, icrt_args, tmp_path, capsys):
    work = tmp_path / "work"
    argv = ["--root", str(dataset), "--repo_id", REPO_ID, "--policies", "icrt_histat,act",
            "--train_minutes", "10", "--icrt_args_file", str(icrt_args), "--work_dir", str(work)]
    blocks = _dry_run(capsys, *argv)
    assert list(blocks)[:2] == ["calibrate icrt_histat (to run)", "calibrate act (to run)"]
    cal = blocks["calibrate act (to run)"][0]
    assert (_opt(cal, "--steps"), _opt(cal, "--log_freq")) == ("40", "10")
    assert _opt(cal, "--save_checkpoint") == "false"
    assert _opt(cal, "--policy.chunk_size") == "30"  # the policy's own training command, shortened
    assert _opt(blocks["act_lr0.0001"][0], "--steps") == pc.CALIBRATED
    assert _opt(blocks["act_lr0.0001"][0], "--save_checkpoint") is None

    # A finished calibration with the same command gives the real step count: 600 s / 0.25 s.
    (work / "calibrate_act").mkdir(parents=True)
    (work / "calibrate_act" / "calibration.json").write_text(json.dumps({"cmd": cal, "sec_per_step": 0.25}))
    blocks = _dry_run(capsys, *argv)
    assert "calibrate act (cached: 2400 steps)" in blocks
    assert _opt(blocks["act_lr0.0001"][0], "--steps") == "2400"
    assert _opt(blocks["icrt_histat_lr0.0001"][0], "--steps") == pc.CALIBRATED


def test_calibration_times_the_log_and_leaves_no_checkpoint(dataset, icrt_args, tmp_path, monkeypatch):
    args = pc.parse_args(["--root", str(dataset), "--repo_id", REPO_ID, "--policies", "act",
                          "--train_minutes", "2", "--icrt_args_file", str(icrt_args)])
    cal_dir = tmp_path / "calibrate_act"
    cmd = pc.train_cmd(args, "act", 1e-4, cal_dir / "train", 40, calibration=True)
    calls = []

    def fake_train(cmd, log, threads=None):  # what lerobot-train leaves: its log and an output folder
        calls.append(cmd)
        (cal_dir / "train" / "checkpoints").mkdir(parents=True)
        log.write_text(CANNED_LOG)
        return 21.0

    monkeypatch.setattr(compare_runs, "run_logged", fake_train)
    cal = compare_runs.calibrate(compare_runs.Calibration("act", cmd, 40, 10), cal_dir, args)
    assert cal.sec_per_step == pytest.approx(0.25) and len(cal.windows) == 4 and cal.wall_s == 21.0
    assert not (cal_dir / "train").exists() and (cal_dir / "train.log").is_file()
    again = compare_runs.calibrate(compare_runs.Calibration("act", cmd, 40, 10), cal_dir, args)  # same command: reused
    assert len(calls) == 1 and again.sec_per_step == pytest.approx(0.25)


def test_env_and_selection_options_reach_both_clis(dataset, icrt_args, tmp_path, capsys):
    blocks = _dry_run(capsys, "--root", str(dataset), "--repo_id", REPO_ID, "--policies", "act", "--env_type",
                      "robosuite", "--env_robot", "UR5e", "--select_episodes", "20", "--eval_episodes", "30",
                      "--icrt_args_file", str(icrt_args), "--work_dir", str(tmp_path))
    train, ev, select = blocks["act_lr0.0001"]
    for cmd in (train, ev, select):
        assert (_opt(cmd, "--env.type"), _opt(cmd, "--env.task"), _opt(cmd, "--env.robot"),
                _opt(cmd, "--env.obs_type")) == ("robosuite", "Lift", "UR5e", "state")
    # the default seeds come from lerobot_histat.seeds (evaluation: validation; lr choice: the retired test_2026)
    assert (_opt(ev, "--seed"), _opt(ev, "--eval.n_episodes")) == (str(first_seed("validation")), "30")
    assert (_opt(select, "--seed"), _opt(select, "--eval.n_episodes")) == (str(first_seed("test_2026")), "20")
    assert _opt(select, "--output_dir").endswith("act_lr0.0001/select")


@pytest.mark.parametrize("extra, message", [
    (["--select_episodes", "10", "--select_start_seed", "100040"], "overlap the evaluation seeds"),
    (["--env_robot", "UR5e"], "--env_robot is robosuite's"),
    (["--common_args=--steps=10"], "--steps is set by the script.*--steps/--train_minutes"),
    (["--act_args=--policy.optimizer_lr=1e-3"], "use --lrs instead"),
    (["--common_args=--policy.dim_model 256"], "not a --key=value option"),
    (["--policies", "act,dp"], "--policies must be"),
    (["--lrs", "1e-4,1e-4"], "distinct positive learning rates"),
])
def test_bad_options_are_clear_usage_errors(dataset, icrt_args, capsys, extra, message):
    with pytest.raises(SystemExit):
        pc.parse_args(["--root", str(dataset), "--repo_id", REPO_ID, "--icrt_args_file", str(icrt_args),
                       *extra])
    assert re.search(message, capsys.readouterr().err), message


def test_not_a_dataset_names_the_recording_command(tmp_path, icrt_args, capsys):
    with pytest.raises(SystemExit):
        pc.parse_args(["--root", str(tmp_path), "--repo_id", "x", "--icrt_args_file", str(icrt_args)])
    err = capsys.readouterr().err
    assert "is not a LeRobotDataset" in err and "lerobot-histat-record --env.type=maniskill" in err


def test_the_demo_args_file_reaches_the_icrt_commands(dataset, tmp_path):
    """The real configs/icrt_histat_cpu.args, whatever it holds today: its --policy.* lines are in the
    icrt commands, except the options the script owns (type, device, hub, lr)."""
    args = pc.parse_args(["--root", str(dataset), "--repo_id", REPO_ID, "--steps", "5"])
    expected, _ = pc.read_icrt_args(pc.ICRT_ARGS_FILE)
    cmd = pc.train_cmd(args, "bc_transformer", 1e-4, tmp_path / "train", 5)
    for key, value in expected:
        want = "false" if key == "--policy.use_prompt" else value
        assert _opt(cmd, key) == want, key


def test_finished_runs_are_reused_and_the_lr_is_chosen_on_the_selection_seeds(dataset, icrt_args, tmp_path,
                                                                             monkeypatch):
    args = pc.parse_args(["--root", str(dataset), "--repo_id", REPO_ID, "--policies", "act,act_histat",
                          "--lrs", "1e-4,3e-4", "--eval_episodes", "4", "--select_episodes", "2",
                          "--steps", "5",
                          "--icrt_args_file", str(icrt_args), "--work_dir", str(tmp_path)])

    def must_not_run(*a, **k):
        raise AssertionError("a finished run was executed again")

    monkeypatch.setattr(compare_runs, "run_logged", must_not_run)
    # (main seeds, selection seeds): act's 3e-4 wins on selection but loses on the main seeds.
    outcome = {("act", 1e-4): (3, 0), ("act", 3e-4): (1, 2),
               ("act_histat", 1e-4): (2, 1), ("act_histat", 3e-4): (4, 1)}
    done = []
    for run, run_dir in pc.plan_runs(args, tmp_path, {"act": 5, "act_histat": 5}):
        k, ks = outcome[(run.policy, run.lr)]
        (run_dir / "train" / "checkpoints" / "last" / "pretrained_model").mkdir(parents=True)
        finished = compare_runs.Run(**{**asdict(run), "train_s": 60.0, "trained_utc": "t", "eval_s": 30.0,
                             "successes": k, "n_episodes": 4, "wilson_95": wilson(k, 4), "select_s": 9.0,
                             "select_successes": ks, "select_n_episodes": 2,
                             "select_wilson_95": wilson(ks, 2)})
        (run_dir / "run.json").write_text(json.dumps(asdict(finished)))
        again = compare_runs.execute(run, run_dir, args)
        assert (again.successes, again.select_successes, again.train_s) == (k, ks, 60.0)
        done.append({**asdict(again), "name": again.name})

    chosen = compare_report.choose(done, select=True)
    assert {p: r["lr"] for p, r in chosen.items()} == {"act": 3e-4, "act_histat": 1e-4}  # tie -> first lr
    assert compare_report.choose(done, select=False)["act"]["lr"] == 1e-4
    settings = {**vars(args), "root": str(args.root),
                "policy_defaults": {p: pc.merge(pc.policy_defaults(args, p)) for p in args.policies}}
    table = compare_report.markdown({"settings": settings, "machine": machine_info(), "finished_utc": "now",
                                     "runs": done})
    assert "| act (cVAE) | 0.0003 | 5 | 1/4 | 25% | 5-70% |" in table  # chosen lr's MAIN-seed result
    assert "| act_histat + histat | 0.0001 | 5 | 2/4 | 50% |" in table
    s0 = first_seed("test_2026")
    assert f"chosen on 2 other episodes (seeds {s0}..{s0 + 1})" in table
    assert "| act (cVAE) (chosen) | 0.0003 |" in table and "lerobot-train --policy.type=act_histat" in table


def test_main_end_to_end_with_fake_clis(dataset, icrt_args, tmp_path, monkeypatch):
    """main() with lerobot-train/lerobot-eval replaced by fakes: calibration -> budget steps -> runs ->
    JSON + markdown; an odd number of calibrations at --parallel 2 gets a companion."""
    ran = []

    def fake(cmd, log, threads=None):
        ran.append(cmd)
        out = Path(_opt(cmd, "--output_dir"))
        if cmd[0].endswith("lerobot-train"):
            log.write_text(CANNED_LOG)  # 0.25 s per step after the warm-up window
            if _opt(cmd, "--save_checkpoint") != "false":
                (out / "checkpoints" / "last" / "pretrained_model").mkdir(parents=True)
        else:
            out.mkdir(parents=True)
            wins = [True] * 3 + [False] * (int(_opt(cmd, "--eval.n_episodes")) - 3)
            (out / "eval_info.json").write_text(json.dumps({  # LeRobot 0.6's layout
                    "per_task": [{"metrics": {"successes": wins, "sum_rewards": [float(w) for w in wins]}}],
                    "overall": {"n_episodes": len(wins), "eval_s": 1.0}}))
        return 1.0

    monkeypatch.setattr(compare_runs, "run_logged", fake)
    results = tmp_path / "out" / "cmp.json"
    result = pc.main(["--root", str(dataset), "--repo_id", REPO_ID,
                      "--policies", "icrt_histat,bc_transformer,act", "--train_minutes", "1",
                      "--parallel", "2", "--eval_episodes", "10",
                      "--icrt_args_file", str(icrt_args), "--work_dir", str(tmp_path / "work"),
                      "--results", str(results)])
    calibrations = [c for c in ran if _opt(c, "--save_checkpoint") == "false"]
    assert len(calibrations) == 4  # 3 policies + 1 companion
    assert {c: result["calibrations"][c]["steps"] for c in result["calibrations"]} == {
        "icrt_histat": 240, "bc_transformer": 240, "act": 240}  # 60 s / 0.25 s
    trains = [c for c in ran if c[0].endswith("lerobot-train") and c not in calibrations]
    assert sorted(_opt(c, "--steps") for c in trains) == ["240"] * 3
    assert all(r["successes"] == 3 and r["n_episodes"] == 10 for r in result["runs"])
    assert result["runs"][0]["train_compute_s"] == pytest.approx(240 * 0.25)
    assert not result["failed"] and json.loads(results.read_text())["settings"]["threads"] >= 1
    assert "| act (cVAE) | 0.0001 | 240 | 3/10 | 30% |" in results.with_suffix(".md").read_text()
