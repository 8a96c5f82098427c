"""The suite's tables (markdown, one per paper table), its plot and the smoothness of trained tokenizers.

Every figure is computed from the per-run JSONs under ``results/suite/<profile>/runs/`` (no checkpoint is
needed): a cell pools the test episodes of its finished training seeds (rate and 95% Wilson interval over
all of them) and lists the per-seed rates; a cell with no finished run says "not run". A cell pools runs of
one seed range only (``lerobot_histat.seeds``): the range its table asks for when it has runs there, else the
range most of its runs were evaluated on (a retired one, ``test_2026``, for JSONs written before the test
range moved), and the table says which. Under each success table: Fisher's exact test on pooled counts,
the exact McNemar test on the episodes two configurations share (same scene seed and training seed; runs
with per-episode outcomes only) and the episodes per arm a 6-point gap would need.
"""

from __future__ import annotations

import json
import logging
import math
from itertools import combinations
from pathlib import Path

from lerobot_histat.metrics.stats import wilson_interval
from lerobot_histat.seeds import RETIRED, describe, range_of
from lerobot_histat.suite.plan import (CONVERGENCE_TOKENIZERS, DERIVED_TABLES, TABLES, TASKS, TOKENIZER_LABELS,
                                      Run, table_seeds)

logger = logging.getLogger(__name__)
# The paper's Table IX (500 action latents on RoboCasa) and Table X (A100, RoboCasa).
PAPER_SMOOTHNESS = {"mlp": 5.71, "bin": 12.57, "fast": 5.67, "vq": 4.79, "lfq": 2.34, "lipvq": 0.63, "histat": 0.11}
PAPER_RUNTIME = {"histat": "5.3 min/epoch, converges ~500 epochs", "lipvq": "4.5 min/epoch, converges ~900 epochs"}


def load_results(runs_dir: Path) -> dict[str, dict]:
    return {p.stem: json.loads(p.read_text()) for p in sorted(Path(runs_dir).glob("*.json"))}


def seed_range_of(result: dict) -> str:
    """The ``lerobot_histat.seeds`` range a run JSON's episodes came from: its ``eval_seed_range`` (format 2),
    else the range of its evaluation commands' ``--seed`` values (older JSONs, written when ``test`` started
    at 200000: those read ``test_2026``), else its ``eval_seeds``."""
    if result.get("eval_seed_range"):
        return result["eval_seed_range"]
    starts = [int(a.split("=", 1)[1]) for c in result.get("columns", {}).values() for cmd in c.get("commands", [])
              for a in cmd if a.startswith("--seed=")]
    return range_of(starts) if starts else result.get("eval_seeds", "test")


def columns_of(task: str) -> list[str]:
    return ["trained pairs", "held-out pairs"] if TASKS[task].family else ["task"]


def cell(runs: list[Run], results: dict[str, dict], column: str) -> dict | None:
    """The pooled result of ``runs`` (one configuration, task and planned seed range) in ``column``; runs of
    one seed range only (see the module's doc), the others counted in ``not_pooled``. ``outcomes``: each
    pooled episode's success by ``(training seed, task, scene seed)``, None when a pooled run has no
    per-episode outcomes (JSONs before format 2)."""
    by_range: dict[str, list[tuple[Run, dict]]] = {}
    for r in runs:
        if r.run_id in results:
            by_range.setdefault(seed_range_of(results[r.run_id]), []).append((r, results[r.run_id]["columns"][column]))
    if not by_range:
        return None
    planned = runs[0].eval_seeds
    use = planned if planned in by_range else max(by_range, key=lambda name: len(by_range[name]))
    pooled = by_range[use]
    k, n = sum(c["successes"] for _, c in pooled), sum(c["episodes"] for _, c in pooled)
    lo, hi = wilson_interval(k, n)
    outcomes = None
    if all("per_episode" in c for _, c in pooled):
        outcomes = {(r.train_seed, e["task"], e["seed"]): bool(e["success"]) for r, c in pooled for e in c["per_episode"]}
    return {"successes": k, "episodes": n, "rate": k / n, "wilson95": (lo, hi),
            "per_seed": [c["rate"] for _, c in pooled], "seeds_done": len(pooled), "seeds_planned": len(runs),
            "seed_range": use, "not_pooled": {name: len(v) for name, v in by_range.items() if name != use},
            "outcomes": outcomes}


def _fmt(c: dict | None, table_range: str | None = None) -> str:
    """A cell's text; its seed range is named when it is not the table's (``table_range``)."""
    if c is None:
        return "not run"
    lo, hi = c["wilson95"]
    seeds = ", ".join(f"{100 * r:.0f}" for r in c["per_seed"])
    partial = "" if c["seeds_done"] == c["seeds_planned"] else f"; {c['seeds_done']}/{c['seeds_planned']} seeds"
    other = "".join(f"; {k} on {name} not pooled" for name, k in sorted(c.get("not_pooled", {}).items()))
    where = "" if table_range is None or c.get("seed_range", table_range) == table_range else f" on {c['seed_range']}"
    return f"{100 * c['rate']:.1f}% ({100 * lo:.0f}-{100 * hi:.0f}){where} [{seeds}{partial}{other}]"


def success_table(name: str, all_runs: list[Run], results: dict, profile) -> tuple[str, list[dict]]:
    title, configs, tasks = TABLES[name]
    heads = [(t, col) for t in tasks for col in columns_of(t)]
    episodes, seeds = table_seeds(name, profile)
    own = ", ".join(f"{t} {profile.steps_for(t)}" for t in tasks if profile.steps_for(t) != profile.steps)
    steps = f"{profile.steps} ({own})" if own else f"{profile.steps}"
    per_pair = " (per training pair for the in-context family)" if any(TASKS[t].family for t in tasks) else ""
    grid, rows = [], []
    for config in configs:
        cells = []
        for task, col in heads:
            runs = [r for r in all_runs if r.config.args == config.args and r.config.policy_type == config.policy_type
                    and r.config.act_args == config.act_args and r.task == task and r.eval_seeds == episodes]
            c = cell(runs, results, col)
            cells.append(c)
            rows.append({"table": name, "configuration": config.name, "task": task, "column": col,
                         "seed_range": episodes, **(c or {})})
        grid.append((config, cells))
    # the range the table's figures come from: the planned one unless every finished cell is on another
    used = {c["seed_range"] for _, cells in grid for c in cells if c}
    table_range = used.pop() if len(used) == 1 else episodes
    lines = [f"## {title}", "", f"Profile `{profile.name}`: {profile.demos} demonstrations per task{per_pair}, "
             f"{steps} steps x batch {profile.batch_size}, {profile.eval_episodes} "
             f"{table_range} episodes per seed and column, "
             f"training seeds {list(seeds)}. Cell: success over all finished seeds' {table_range} episodes "
             "(95% Wilson interval) [per-seed %].", ""]
    for retired in sorted({c["seed_range"] for _, cells in grid for c in cells if c} & set(RETIRED)):
        lines += [f"Seed range {describe(retired)}. Cells on it are not clean test figures.", ""]
    lines += ["| configuration | " + " | ".join(f"{t} {c}" if c != "task" else t for t, c in heads) + " |",
              "|---|" + "---|" * len(heads)]
    for config, cells in grid:
        lines.append(f"| {config.name} | " + " | ".join(_fmt(c, table_range) for c in cells) + " |")
    return "\n".join(lines) + "\n", rows


def _versus(p: float, a: dict, b: dict, counts: bool = False) -> str:
    def side(r):
        return f"{r['configuration']} {r['successes']}/{r['episodes']}" if counts else r["configuration"]
    return f"{side(a)} vs {side(b)} (p = {p:.2g})"


def _holm(pvalues: list[float], alpha: float) -> int:
    """How many of the (ascending) ``pvalues`` Holm's step-down keeps at ``alpha``."""
    m, kept = len(pvalues), 0
    while kept < m and pvalues[kept] <= alpha / (m - kept):
        kept += 1
    return kept


def _by_column(rows: list[dict]) -> dict[tuple[str, str], list[dict]]:
    columns: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        if r.get("episodes"):
            columns.setdefault((r["task"], r["column"]), []).append(r)
    return columns


def _where(task: str, col: str) -> str:
    return task if col == "task" else f"{task} {col}"


def pairwise_differences(rows: list[dict], alpha: float = 0.05) -> str:
    """Which configurations of a success table differ: Fisher's exact test on each pair's pooled episodes.

    Non-overlapping Wilson intervals are a stricter bar than a test (two rates can differ with overlapping
    intervals), so each column gets every pair tested, Holm-corrected over that column's pairs. Pooling
    treats episodes of different training seeds as independent, which understates the seed-to-seed spread:
    a pair that survives is a candidate difference, not a settled one.
    """
    from scipy.stats import fisher_exact

    lines = []
    for (task, col), rs in _by_column(rows).items():
        pairs = []
        for a, b in combinations(rs, 2):
            table = [[a["successes"], a["episodes"] - a["successes"]], [b["successes"], b["episodes"] - b["successes"]]]
            pairs.append((float(fisher_exact(table).pvalue), a, b))
        if not pairs:
            continue
        pairs.sort(key=lambda t: t[0])
        m, kept = len(pairs), _holm([t[0] for t in pairs], alpha)
        where = _where(task, col)
        differ = "; ".join(_versus(*pair) for pair in pairs[:kept])
        closest = f"; closest of the rest: {_versus(*pairs[kept], counts=True)}" if kept < m else ""
        lines.append(f"- {where}: {kept} of {m} pairs differ at {alpha} after Holm: {differ or 'none'}{closest}.")
    if not lines:
        return ""
    return ("Pairwise differences (Fisher's exact test on pooled episodes, two-sided, Holm-corrected per column; "
            "pooling ignores the seed-to-seed spread):\n\n" + "\n".join(lines) + "\n")


def mcnemar(a: dict[tuple, bool], b: dict[tuple, bool]) -> tuple[int, int, int, float]:
    """Exact McNemar test on the episodes both outcome maps hold: ``(a only, b only, shared, p)``, the two
    discordant counts, the shared episodes and the two-sided binomial p on the discordant pairs (1 when
    there are none)."""
    from scipy.stats import binomtest

    shared = a.keys() & b.keys()
    a_only = sum(a[k] and not b[k] for k in shared)
    b_only = sum(b[k] and not a[k] for k in shared)
    p = float(binomtest(a_only, a_only + b_only, 0.5).pvalue) if a_only + b_only else 1.0
    return a_only, b_only, len(shared), p


def paired_differences(rows: list[dict], alpha: float = 0.05) -> str:
    """The exact McNemar test for each pair of a column's configurations, on the episodes they share.

    Every configuration of a column is evaluated on the same scenes (scene seeds) with the same training
    seeds, so an episode of one pairs with the other's episode of the same (training seed, task, scene
    seed): the test uses only the pairs where exactly one succeeded, which is more powerful than Fisher's
    test on pooled counts when the scenes' difficulty varies. Holm-corrected over the column's testable
    pairs; a pair with a side without per-episode outcomes (run JSONs before format 2) is not testable.
    """
    lines = []
    for (task, col), rs in _by_column(rows).items():
        if len(rs) < 2:
            continue
        pairs, untestable, unshared = [], 0, 0
        for a, b in combinations(rs, 2):
            if a.get("outcomes") is None or b.get("outcomes") is None:
                untestable += 1
                continue
            a_only, b_only, shared, p = mcnemar(a["outcomes"], b["outcomes"])
            if not shared:
                unshared += 1
                continue
            pairs.append((p, a, b, a_only, b_only, shared))
        where = _where(task, col)
        if not pairs:
            why = "no per-episode outcomes" if untestable else "no shared episodes"
            lines.append(f"- {where}: n/a ({why}).")
            continue
        pairs.sort(key=lambda t: t[0])
        m, kept = len(pairs), _holm([t[0] for t in pairs], alpha)

        def show(t):
            p, a, b, a_only, b_only, shared = t
            return (f"{a['configuration']} vs {b['configuration']} ({a_only}:{b_only} discordant of {shared} "
                    f"shared, p = {p:.2g})")
        differ = "; ".join(show(t) for t in pairs[:kept])
        closest = f"; closest of the rest: {show(pairs[kept])}" if kept < m else ""
        left = "".join(f"; {k} pair{'s' if k != 1 else ''} n/a ({why})"
                       for k, why in ((untestable, "no per-episode outcomes"), (unshared, "no shared episodes")) if k)
        lines.append(f"- {where}: {kept} of {m} pairs differ at {alpha} after Holm: {differ or 'none'}{closest}{left}.")
    if not lines:
        return ""
    return ("Paired differences (exact McNemar test: two-sided binomial test on the discordant episode pairs, "
            "same scene seed and training seed; Holm-corrected per column):\n\n" + "\n".join(lines) + "\n")


def episodes_per_arm(rate: float, gap: float = 0.06, power: float = 0.8, alpha: float = 0.05) -> int:
    """Episodes per configuration a two-sided two-proportion z-test needs to detect ``rate`` vs ``rate`` +-
    ``gap`` (the side towards 50%, the larger variance) with ``power`` at ``alpha`` (normal approximation,
    pooled variance under the null)."""
    from scipy.stats import norm

    p1 = min(max(rate, 0.0), 1.0)
    p2 = p1 + gap if p1 <= 0.5 else p1 - gap
    pbar = (p1 + p2) / 2
    z_a, z_b = norm.ppf(1 - alpha / 2), norm.ppf(power)
    n = (z_a * math.sqrt(2 * pbar * (1 - pbar)) + z_b * math.sqrt(p1 * (1 - p1) + p2 * (1 - p2))) ** 2 / gap ** 2
    return math.ceil(n)


def sample_size_line(rows: list[dict], gap: float = 0.06, power: float = 0.8, alpha: float = 0.05) -> str:
    """One line: per column, the pooled success rate of all its configurations and the episodes per arm
    that would detect a ``gap`` there, beside the episodes a cell has."""
    parts = []
    for (task, col), rs in _by_column(rows).items():
        k, n = sum(r["successes"] for r in rs), sum(r["episodes"] for r in rs)
        parts.append(f"{_where(task, col)} at {100 * k / n:.1f}%: {episodes_per_arm(k / n, gap, power, alpha)} "
                     f"(a cell has up to {max(r['episodes'] for r in rs)})")
    if not parts:
        return ""
    return (f"Sample size: to detect a {100 * gap:.0f}-point gap at the observed rate (all configurations of the "
            f"column pooled) with {100 * power:.0f}% power (two-proportion test, two-sided alpha {alpha}), each "
            f"configuration needs about this many episodes: " + "; ".join(parts) + ".\n")


def finished_main_runs(all_runs: list[Run], results: dict, tok: str, task: str) -> list[Run]:
    """The finished runs of the main table's "ICRT + <tok>" row on ``task`` (the tokenizer's defaults)."""
    return [r for r in all_runs if r.config.policy_type == "icrt_histat" and r.task == task
            and r.config.args == (f"--policy.tokenizer.type={tok}",) and r.run_id in results]


def smoothness_table(all_runs: list[Run], results: dict, score_of) -> tuple[str, list[dict]]:
    """Both smoothness forms of the trained tokenizers of the main table's PickCube runs (500 actions of
    the task's demonstrations, normalised as the policy does), next to the paper's Table IX. ``score_of(run)``
    gives a run's scores (stored in its JSON when it finished) or None when they cannot be had."""
    lines = ["## Latent smoothness of the trained tokenizers (Table IX)", "",
             "500 consecutive demonstration actions of the task (episodes never bridged) through each trained "
             "policy's tokenizer. *ours*: least-energy score normalised by the trajectory's spread "
             "(`lerobot_histat.metrics.least_energy_smoothness`); *LipVQ-VAE form*: the plain sum of squared "
             "second differences (`lipvq_smoothness`, as LipVQ-VAE's smoothness.py). Mean over seeds. MLP, Bin "
             "and FAST are the embeddings the policy's loss trained. The paper's values are on RoboCasa.", "",
             "| tokenizer | task | ours | LipVQ-VAE form | distinct latents / scored | paper | seeds |",
             "|---|---|---:|---:|---:|---:|---:|"]
    rows = []
    for tok in TOKENIZER_LABELS:
        for task in TABLES["main"][2]:
            if TASKS[task].family:
                continue
            runs = finished_main_runs(all_runs, results, tok, task)
            scored = [(r, s) for r in runs if (s := score_of(r)) is not None]
            if not scored:
                what = "not run" if not runs else "not scored"
                lines.append(f"| {TOKENIZER_LABELS[tok]} | {task} | {what} | {what} | | {PAPER_SMOOTHNESS[tok]} | "
                             f"0{f' ({len(runs)} without scores or checkpoint)' if runs else ''} |")
                continue
            scores = [s for _, s in scored]
            mean = {k: sum(s[k] for s in scores) / len(scores) for k in ("least_energy", "lipvq")}
            distinct = f"{scores[0]['distinct_latents']} / {scores[0]['n_latents']}"
            missing = len(runs) - len(scored)
            lines.append(f"| {TOKENIZER_LABELS[tok]} | {task} | {mean['least_energy']:.3f} | {mean['lipvq']:.4g} | "
                         f"{distinct} | {PAPER_SMOOTHNESS[tok]} | {len(scored)}"
                         f"{f' ({missing} without scores or checkpoint)' if missing else ''} |")
            rows.append({"table": "smoothness", "tokenizer": tok, "task": task, **mean, "per_seed": scores,
                         "run_ids": [r.run_id for r, _ in scored], "paper": PAPER_SMOOTHNESS[tok]})
    return "\n".join(lines) + "\n", rows


def mean_curve(done: list[dict]) -> list[tuple[int, float]]:
    """Validation action L1 per step, averaged over the runs that measured it, at the steps all of them have."""
    curves = [{c["step"]: c["l1"] for c in d["validation_curve"]} for d in done if d.get("validation_curve")]
    if not curves:
        return []
    steps = sorted(set.intersection(*(set(c) for c in curves)))
    return [(s, sum(c[s] for c in curves) / len(curves)) for s in steps]


def steps_to(curve: list[tuple[int, float]], threshold: float) -> int | None:
    """The first checkpoint step whose validation L1 is at or below ``threshold``."""
    return next((s for s, v in curve if v <= threshold + 1e-12), None)


def runtime_table(all_runs: list[Run], results: dict) -> tuple[str, list[dict]]:
    lines = ["## Runtime, HiST-AT vs LipVQ-VAE in the same suite (Table X)", "",
             "Training wall time per 1,000 steps (lerobot-train, including its start-up and data loading) and "
             "lerobot-eval time per task column, mean over finished seeds, same machine and profile. "
             "Convergence: the action L1 on demonstrations recorded on validation seeds at a checkpoint every "
             "`val_every` steps (`lerobot_histat.metrics.validation_loss`), averaged over the seeds that "
             "measured it; the fixed loss is the higher of the two tokenizers' final values on the task (both "
             "reach it), and each row says at which checkpoint its mean curve first does.", "",
             "| tokenizer | task | train s / 1000 steps | eval s per column | seeds | final validation L1 | "
             "steps to the fixed L1 | paper (RoboCasa, A100) |",
             "|---|---|---:|---:|---:|---:|---|---|"]
    rows = []
    for task in TABLES["main"][2]:
        done = {tok: [results[r.run_id] for r in finished_main_runs(all_runs, results, tok, task)]
                for tok in CONVERGENCE_TOKENIZERS}
        curves = {tok: mean_curve(d) for tok, d in done.items()}
        threshold = max(c[-1][1] for c in curves.values()) if all(curves.values()) else None
        for tok in CONVERGENCE_TOKENIZERS:
            if not done[tok]:
                lines.append(f"| {TOKENIZER_LABELS[tok]} | {task} | not run | not run | 0 | - | - | "
                             f"{PAPER_RUNTIME[tok]} |")
                continue
            d = done[tok]
            train = sum(r["train_s_per_1000_steps"] for r in d) / len(d)
            ev = sum(sum(c["eval_s"] for c in r["columns"].values()) / len(r["columns"]) for r in d) / len(d)
            curve = curves[tok]
            measured = sum(bool(r.get("validation_curve")) for r in d)
            final = f"{curve[-1][1]:.4f} ({measured} seed{'s' if measured != 1 else ''})" if curve else "-"
            if threshold is None:
                reach, steps = ("not measured: " + ("no validation curve" if not curve else
                                                     "the other tokenizer has none")), None
            else:
                steps = steps_to(curve, threshold)
                reach = f"{steps} (L1 <= {threshold:.4f})"
            lines.append(f"| {TOKENIZER_LABELS[tok]} | {task} | {train:.0f} | {ev:.0f} | {len(d)} | {final} | "
                         f"{reach} | {PAPER_RUNTIME[tok]} |")
            rows.append({"table": "runtime", "tokenizer": tok, "task": task, "train_s_per_1000_steps": train,
                         "eval_s_per_column": ev, "seeds": len(d), "validation_curve": curve,
                         "fixed_validation_l1": threshold, "steps_to_fixed_l1": steps})
    return "\n".join(lines) + "\n", rows


def plot(rows: list[dict], path: Path) -> Path | None:
    """Success with 95% intervals per configuration, one panel per (table, task column) that has data."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels: dict[tuple, list[dict]] = {}
    for r in rows:
        if "rate" in r:
            panels.setdefault((r["table"], r["task"], r["column"], r["seed_range"]), []).append(r)
    if not panels:
        return None
    fig, axes = plt.subplots(len(panels), 1, figsize=(7, 0.45 * sum(len(v) for v in panels.values()) + 1.2 * len(panels)),
                             squeeze=False)
    for ax, ((table, task, col, seed_range), rs) in zip(axes[:, 0], panels.items()):
        y = range(len(rs))
        rates = [100 * r["rate"] for r in rs]
        err = [[100 * (r["rate"] - r["wilson95"][0]) for r in rs], [100 * (r["wilson95"][1] - r["rate"]) for r in rs]]
        ax.barh(list(y), rates, xerr=err, color="tab:blue", alpha=0.7, capsize=3)
        ax.set_yticks(list(y), [r["configuration"] for r in rs])
        ax.set_xlim(0, 100)
        ax.invert_yaxis()
        # the act_search table chooses settings, so its episodes are validation seeds; the others, test seeds
        ax.set_title(f"{table}: {task}" + ("" if col == "task" else f" ({col})") + f", {seed_range} seeds",
                     fontsize=9)
    axes[-1, 0].set_xlabel("success % (95% Wilson interval)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(tables: list[str], all_runs: list[Run], results_dir: Path, profile, score_of,
                 header: str = "") -> Path:
    results = load_results(Path(results_dir) / "runs")
    mine = [results[r.run_id] for r in all_runs if r.run_id in results]
    # a run that evaluated another run's checkpoint (``training_of``) trained nothing itself
    train_h = sum(d["train_wall_s"] for d in mine if "training_of" not in d) / 3600
    eval_h = sum(c["eval_s"] for d in mine for c in d["columns"].values()) / 3600
    cost = (f"{len(mine)}/{len(all_runs)} runs finished; their training took {train_h:.2f} h and evaluation "
            f"{eval_h:.2f} h of wall time (recording: `record_*.log` and `.suite_recorded.json` under the work dir).")
    parts, rows = [f"# Suite results, profile `{profile.name}`", "", header, "", cost, ""], []
    for name in tables:
        if name in TABLES:
            md, r = success_table(name, all_runs, results, profile)
            for extra in (pairwise_differences(r), paired_differences(r), sample_size_line(r)):
                md += f"\n{extra}" if extra else ""
        elif name == "smoothness":
            md, r = smoothness_table(all_runs, results, score_of)
        elif name == "runtime":
            md, r = runtime_table(all_runs, results)
        else:
            raise ValueError(f"unknown table {name!r}; choose from {[*TABLES, *DERIVED_TABLES]}")
        parts.append(md)
        rows += r
    out = Path(results_dir)
    png = plot(rows, out / "success.png")
    if png:
        parts.append(f"![success per configuration]({png.name})\n")
    (out / "tables.md").write_text("\n".join(parts))
    # the per-episode outcomes stay in the run JSONs
    kept = [{k: v for k, v in r.items() if k != "outcomes"} for r in rows]
    (out / "tables.json").write_text(json.dumps(kept, indent=1, default=str) + "\n")
    return out / "tables.md"
