"""Two in-context table runs of the same cell, paired episode by episode (same seeds, same prompt draws): per
measure, the episodes only one run had and the exact McNemar test.

Measures: StackOrder cells (``StageOutcome``): stage 1 and stage 2 of the judged order at some step, and with
full-length cells each still standing at the last step; CubeToZone cells (``EpisodeOutcome``): the prompt's
pair placed at some step, and with full-length cells still placed at the last step.

    python benchmarks/icl_paired.py --label_a "as output" --label_b "gripper snapped" \\
        --cell trained outputs/icl_stack_general/table_test/right_prompt_trained.json \\
                       outputs/icl_stack_general/table_test_snap/right_prompt_trained.json \\
        --cell held_out ... --out results/icl_stack/snap_paired_test.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from lerobot_histat.metrics.stage_following import N_STAGES
from lerobot_histat.metrics.stats import format_share as share
from lerobot_histat.suite.report import mcnemar


def measures(path: str) -> dict[str, dict[int, bool]]:
    """``{measure: {seed: bool}}`` of a cell file."""
    episodes = json.loads(Path(path).read_text())["episodes"]
    full = all(e.get("full_length") for e in episodes)
    out: dict[str, dict[int, bool]] = {}
    if episodes and "max_stages" in episodes[0]:
        for stage in range(1, N_STAGES + 1):
            out[f"stage {stage}"] = {int(e["seed"]): e["max_stages"] >= stage for e in episodes}
            if full:
                out[f"stage {stage} at the end"] = {int(e["seed"]): e["stages_at_end"] >= stage for e in episodes}
    else:
        out["the prompt's pair placed"] = {int(e["seed"]): e["prompt_task_first_step"] is not None for e in episodes}
        if full:
            out["still placed at the end"] = {int(e["seed"]): bool(e["prompt_task_at_end"]) for e in episodes}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--label_a", required=True)
    p.add_argument("--label_b", required=True)
    p.add_argument("--cell", nargs=3, action="append", metavar=("COLUMN", "A_CELL", "B_CELL"), required=True)
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    rows = []
    lines = [f"| column | measure | {a.label_a} | {a.label_b} | only {a.label_a} / only {a.label_b} | exact McNemar p |",
             "|---|---|---|---|---|---|"]
    for column, path_a, path_b in a.cell:
        ma, mb = measures(path_a), measures(path_b)
        for name in [m for m in ma if m in mb]:
            ra, rb = ma[name], mb[name]
            if ra.keys() != rb.keys():
                raise SystemExit(f"{column}: the two cells hold other seeds ({len(ra)} and {len(rb)}); not paired")
            a_only, b_only, n, p_value = mcnemar(ra, rb)
            row = {"column": column, "measure": name, "n": n, "a": sum(ra.values()), "b": sum(rb.values()),
                   "a_only": a_only, "b_only": b_only, "p": p_value, "a_cell": path_a,
                   "b_cell": path_b}
            rows.append(row)
            lines.append(f"| {column} | {name} | {share(row['a'], n)} | {share(row['b'], n)} | {a_only} / {b_only} "
                         f"| {row['p']:.2g} |")
    table = "\n".join(lines)
    print(table)
    out = Path(a.out)
    out.write_text(json.dumps({"command": "python benchmarks/icl_paired.py " + " ".join(
        sys.argv[1:] if argv is None else argv), "label_a": a.label_a, "label_b": a.label_b, "rows": rows,
        "markdown": table}, indent=1))
    out.with_suffix(".md").write_text(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
