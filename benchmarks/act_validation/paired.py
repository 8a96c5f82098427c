"""Paired comparison of two ACT configurations over training seeds, from lerobot-eval's ``eval_info.json``.

Each pair is one training seed: configuration A's and B's runs, evaluated on the same scene seeds in the same
order, so episode i of one pairs with episode i of the other. Per seed: successes and the exact McNemar test on
the discordant episodes; pooled: the same test on all seeds' discordant episodes together (the pairs are
independent across seeds), which is what decides.

    python benchmarks/act_validation/paired.py --label_a "dropout 0.1" --label_b "dropout 0" \\
        --pair 1000 results/act_validation/act_env/eval_info.json results/act_validation/act_env_dropout0/eval_info.json \\
        --pair 1001 ... --out results/act_validation/dropout_paired.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from lerobot_histat.metrics.stats import format_share as share
from lerobot_histat.suite.report import mcnemar


def successes(path: str) -> list[bool]:
    info = json.loads(Path(path).read_text())
    tasks = info["per_task"]
    if len(tasks) != 1:
        raise SystemExit(f"{path}: expected one task, found {len(tasks)}")
    return [bool(s) for s in tasks[0]["metrics"]["successes"]]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--label_a", required=True)
    p.add_argument("--label_b", required=True)
    p.add_argument("--pair", nargs=3, action="append", metavar=("SEED", "A_EVAL_INFO", "B_EVAL_INFO"), required=True)
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    rows, a_tot, b_tot, n_tot, a_only_tot, b_only_tot = [], 0, 0, 0, 0, 0
    for seed, path_a, path_b in a.pair:
        sa, sb = successes(path_a), successes(path_b)
        if len(sa) != len(sb):
            raise SystemExit(f"seed {seed}: {len(sa)} episodes in {path_a}, {len(sb)} in {path_b}; not paired")
        a_only, b_only, _n, p_value = mcnemar(dict(enumerate(sa)), dict(enumerate(sb)))
        rows.append({"training_seed": int(seed), "a": path_a, "b": path_b, "n": len(sa), "a_successes": sum(sa),
                     "b_successes": sum(sb), "a_only": a_only, "b_only": b_only, "p": p_value})
        a_tot, b_tot, n_tot = a_tot + sum(sa), b_tot + sum(sb), n_tot + len(sa)
        a_only_tot, b_only_tot = a_only_tot + a_only, b_only_tot + b_only
    pooled_a = {(r["training_seed"], i): x for r in rows for i, x in enumerate(successes(r["a"]))}
    pooled_b = {(r["training_seed"], i): x for r in rows for i, x in enumerate(successes(r["b"]))}
    pooled = {"n": n_tot, "a_successes": a_tot, "b_successes": b_tot, "a_only": a_only_tot, "b_only": b_only_tot,
              "p": mcnemar(pooled_a, pooled_b)[3]}
    lines = [f"| training seed | {a.label_a} | {a.label_b} | only {a.label_a} / only {a.label_b} | exact McNemar p |",
             "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['training_seed']} | {share(r['a_successes'], r['n'])} | {share(r['b_successes'], r['n'])} "
                     f"| {r['a_only']} / {r['b_only']} | {r['p']:.3g} |")
    lines.append(f"| pooled | {share(a_tot, n_tot)} | {share(b_tot, n_tot)} | {a_only_tot} / {b_only_tot} "
                 f"| {pooled['p']:.3g} |")
    table = "\n".join(lines)
    print(table)
    out = Path(a.out)
    out.write_text(json.dumps({"command": "python benchmarks/act_validation/paired.py " + " ".join(
        sys.argv[1:] if argv is None else argv), "label_a": a.label_a, "label_b": a.label_b, "seeds": rows,
        "pooled": pooled, "markdown": table}, indent=1))
    out.with_suffix(".md").write_text(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
