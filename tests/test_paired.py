"""The paired comparisons (benchmarks/icl_paired.py, benchmarks/act_validation/paired.py) on hand-made files."""

from __future__ import annotations

import json

import pytest

from benchmarks.icl_paired import main as icl_paired
from benchmarks.icl_paired import measures


def _stack_cell(path, stages_by_seed, full_length=True):
    eps = [{"seed": s, "max_stages": m, "stages_at_end": end, "full_length": full_length}
           for s, (m, end) in stages_by_seed.items()]
    path.write_text(json.dumps({"episodes": eps}))
    return str(path)


def test_stack_cells_are_paired_by_seed_per_stage(tmp_path):
    a = _stack_cell(tmp_path / "a.json", {1: (1, 0), 2: (0, 0), 3: (2, 2), 4: (1, 1)})
    b = _stack_cell(tmp_path / "b.json", {4: (2, 2), 3: (2, 2), 2: (2, 1), 1: (1, 1)})  # other order, same seeds
    m = measures(a)
    assert set(m) == {"stage 1", "stage 2", "stage 1 at the end", "stage 2 at the end"}
    out = tmp_path / "p.json"
    icl_paired(["--label_a", "A", "--label_b", "B", "--cell", "trained", a, b, "--out", str(out)])
    rows = {r["measure"]: r for r in json.loads(out.read_text())["rows"]}
    assert (rows["stage 2"]["a"], rows["stage 2"]["b"], rows["stage 2"]["a_only"], rows["stage 2"]["b_only"]) == (1, 3, 0, 2)
    assert (rows["stage 1 at the end"]["a_only"], rows["stage 1 at the end"]["b_only"]) == (0, 2)
    assert rows["stage 1"]["p"] == 1.0  # one discordant episode
    c = _stack_cell(tmp_path / "c.json", {1: (1, 0), 9: (0, 0)})
    with pytest.raises(SystemExit, match="not paired"):
        icl_paired(["--label_a", "A", "--label_b", "B", "--cell", "trained", a, c, "--out", str(out)])


def test_cube_to_zone_cells_measure_placed_and_still_placed(tmp_path):
    eps = [{"seed": 1, "prompt_task_first_step": 40, "prompt_task_at_end": False, "full_length": True},
           {"seed": 2, "prompt_task_first_step": None, "prompt_task_at_end": False, "full_length": True}]
    (tmp_path / "z.json").write_text(json.dumps({"episodes": eps}))
    m = measures(str(tmp_path / "z.json"))
    assert m == {"the prompt's pair placed": {1: True, 2: False}, "still placed at the end": {1: False, 2: False}}


def test_act_runs_are_paired_by_episode_and_pooled_over_seeds(tmp_path):
    from benchmarks.act_validation.paired import main as act_paired

    def info(name, successes):
        path = tmp_path / name
        path.write_text(json.dumps({"per_task": [{"metrics": {"successes": successes}}]}))
        return str(path)

    out = tmp_path / "act.json"
    act_paired(["--label_a", "A", "--label_b", "B", "--pair", "1", info("a1", [True, False, False]),
                info("b1", [True, True, True]), "--pair", "2", info("a2", [False, True]), info("b2", [True, True]),
                "--out", str(out)])
    r = json.loads(out.read_text())
    assert [(s["a_only"], s["b_only"]) for s in r["seeds"]] == [(0, 2), (0, 1)]
    assert (r["pooled"]["a_successes"], r["pooled"]["b_successes"], r["pooled"]["b_only"], r["pooled"]["n"]) == (2, 5, 3, 5)
    assert r["pooled"]["p"] == pytest.approx(0.25)
