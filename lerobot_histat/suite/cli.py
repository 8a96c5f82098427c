"""``lerobot-histat-suite``: the paper's comparisons, from nothing, resumable.

    lerobot-histat-suite --profile tiny                     # plumbing, about a minute per run
    lerobot-histat-suite --profile cpu --tables main --tasks PickCube --max_runs 4   # a sitting's worth
    lerobot-histat-suite --profile cpu --dry_run            # what is planned, done and left
    lerobot-histat-suite --profile cpu --report_only        # tables and plot from the finished runs
    lerobot-histat-suite --profile gpu --parallel 3         # three runs at once on one GPU

Records each task's demonstrations with our experts (once per profile), trains every configuration with
``lerobot-train`` on the same data, budget and training seeds, evaluates with ``lerobot-eval`` on test
seeds (``lerobot_histat.seeds``), writes ``results/suite/<profile>/runs/<run>.json`` per run, then
``tables.md``, ``tables.json`` and ``success.png`` beside them. Rerun the same command to go on: finished
runs are kept, an interrupted one restarts from nothing, and one evaluated on a retired seed range
(``test_2026``) is evaluated again on the current one (its old JSON moves to ``runs/retired/``).
``--report_only`` needs nothing but the run JSONs (no checkpoints, no work dir).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from tqdm import tqdm

from lerobot_histat.bench.machine import machine_line
from lerobot_histat.suite.parallel import execute_parallel
from lerobot_histat.suite.plan import plan, table_names
from lerobot_histat.suite.profiles import PROFILES, get_profile
from lerobot_histat.suite.report import write_report
from lerobot_histat.suite.runner import Suite

logger = logging.getLogger("lerobot_histat.suite")


def _csv(text: str | None) -> list[str] | None:
    return [t for t in text.split(",") if t] if text else None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="lerobot-histat-suite", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--profile", required=True, choices=sorted(PROFILES))
    ap.add_argument("--tables", default=",".join(table_names()),
                    help=f"comma-separated, from {table_names()} (default: all)")
    ap.add_argument("--tasks", default=None, help="comma-separated subset of each table's tasks")
    ap.add_argument("--work_dir", type=Path, default=None, help="data, checkpoints, logs (default outputs/suite/<profile>)")
    ap.add_argument("--results_dir", type=Path, default=None, help="run JSONs and tables (default results/suite/<profile>)")
    ap.add_argument("--only", default=None,
                    help="comma-separated: run only runs whose id contains one of these (e.g. histat,act__)")
    ap.add_argument("--max_runs", type=int, default=None, help="stop after this many new runs (a sitting's worth)")
    ap.add_argument("--parallel", type=int, default=1, metavar="N",
                    help="train and evaluate up to N runs at once (default 1: one after the other). For a GPU "
                         "that one small run does not fill. Each task's data is recorded first, once; each run "
                         "keeps its own work folder and logs and writes its JSON atomically, so a suite stays "
                         "resumable. Not on a 2-core CPU: two trainings at once there were each ~7x slower "
                         "(2.4-2.9 s a step against 0.33-0.37 s alone, docs/suite.md), so 1 is right there")
    ap.add_argument("--dry_run", action="store_true", help="print the plan (done / to do) and exit")
    ap.add_argument("--report_only", action="store_true", help="write the tables from finished runs and exit")
    a = ap.parse_args(argv)
    if a.parallel < 1:
        ap.error(f"--parallel must be >= 1, got {a.parallel}")
    thread = " [%(threadName)s]" if a.parallel > 1 else ""  # which run's thread a line comes from
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s %(levelname)s{thread} %(name)s: %(message)s",
                        force=True)
    profile = get_profile(a.profile)
    tables = _csv(a.tables) or table_names()
    try:
        runs = plan(profile, tables, _csv(a.tasks))
    except ValueError as e:
        ap.error(str(e))
    suite = Suite(a.work_dir or Path("outputs/suite") / profile.name, a.results_dir or Path("results/suite") / profile.name)
    only = _csv(a.only)
    done = {r.run_id for r in runs if suite.is_done(r)}
    stale = {r.run_id for r in runs if r.run_id not in done and suite.result_path(r).is_file()}
    todo = [r for r in runs if r.run_id not in done and (not only or any(o in r.run_id for o in only))]
    print(f"profile {profile.name}: {len(runs)} runs planned for tables {tables}, {len(runs) - len(todo)} done "
          f"or filtered out, {len(todo)} to do"
          + (f" ({len(stale)} of them finished on a retired seed range, to evaluate again)" if stale else ""))
    if a.dry_run:
        for r in runs:
            mark = "x" if r.run_id in done else "r" if r.run_id in stale else " "
            print(f"  [{mark}] {r.run_id}  ({r.config.name})")
        if stale:
            print("  [r]: evaluated on a retired seed range (lerobot_histat.seeds.RETIRED); the report shows it, "
                  "a run evaluates it again on the current range")
        return 0
    failures = []
    if not a.report_only:
        todo = todo[: a.max_runs] if a.max_runs is not None else todo
        if a.parallel > 1:  # data first, then up to N runs at once (lerobot_histat.suite.parallel)
            bar = tqdm(total=len(todo), desc=f"suite runs ({a.parallel} at once)", unit="run")

            def done_one(run, res, seconds):
                cols = ", ".join(f"{k} {v['successes']}/{v['episodes']}" for k, v in res["columns"].items())
                logger.info("%s done in %.0f s: %s", run.run_id, seconds, cols)
                bar.update()

            failures += execute_parallel(suite, todo, a.parallel, on_done=done_one)
            bar.close()
        for run in tqdm(todo if a.parallel == 1 else [], desc="suite runs", unit="run", disable=a.parallel > 1):
            t0 = time.perf_counter()
            try:
                res = suite.execute(run)
            except RuntimeError as e:  # one failing configuration must not stop the others
                logger.error("%s failed: %s", run.run_id, e)
                failures.append(run.run_id)
                continue
            cols = ", ".join(f"{k} {v['successes']}/{v['episodes']}" for k, v in res["columns"].items())
            logger.info("%s done in %.0f s: %s", run.run_id, time.perf_counter() - t0, cols)
    md = write_report(tables, runs, suite.results, profile, suite.smoothness,
                      header=f"Machine: {machine_line()}. Command: `lerobot-histat-suite {' '.join(sys.argv[1:] if argv is None else argv)}`.")
    print(f"tables: {md}")
    if failures:
        print(f"{len(failures)} runs failed (their logs are under {suite.work / 'runs'}): {failures}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
