"""``lerobot-histat-suite --parallel N``: up to N runs at once (one GPU that one small run does not fill).

Each run is one thread that drives its own subprocesses (``lerobot-train``, ``lerobot-eval``) through
:meth:`~lerobot_histat.suite.runner.Suite.execute`, exactly as a sequential suite does: its work folder and
logs are its own (``<work>/runs/<run_id>/``: ``train.log``, the eval logs), its JSON is written atomically
when it finishes, and an interrupted suite resumes as after a sequential one (finished runs kept, the
others restarted from nothing). Two things happen outside the pool:

* every task's data is recorded once, before any run starts (two runs recording into one dataset at once
  would corrupt it; a task whose recording fails has its runs counted as failed, the others go on);
* a run that trains exactly as an earlier run of the plan (the same ``training_id``: an ``act_search``
  point at the table's setting) waits for that run, so that it evaluates its checkpoint instead of
  training it a second time, as it does in a sequential suite.

On a 2-core CPU this is slower, not faster: two trainings at once took 2.4-2.9 s a step each instead of
0.33-0.37 s alone (docs/suite.md, "Cost"), about 7x slower each. It is for a GPU with room to spare.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait

from lerobot_histat.suite.plan import Run

logger = logging.getLogger(__name__)


def waits_for(runs: list[Run]) -> dict[str, str]:
    """``run_id -> run_id`` of the earlier run in ``runs`` that trains identically (same ``training_id``)."""
    first: dict[str, str] = {}
    deps: dict[str, str] = {}
    for r in runs:
        if r.training_id in first:
            deps[r.run_id] = first[r.training_id]
        else:
            first[r.training_id] = r.run_id
    return deps


def record_all(suite, runs: list[Run]) -> dict[str, str]:
    """Record each task's data (in plan order, one task after the other) before any run starts; returns
    ``task -> error`` for the tasks whose recording failed."""
    failed: dict[str, str] = {}
    for task in dict.fromkeys(r.task for r in runs):
        profile = next(r.profile for r in runs if r.task == task)
        try:
            suite.data(task, profile)
        except RuntimeError as e:
            logger.error("recording %s failed; its runs are skipped: %s", task, e)
            failed[task] = str(e)
    return failed


def execute_parallel(suite, runs: list[Run], parallel: int,
                     on_done: Callable[[Run, dict, float], None] | None = None) -> list[str]:
    """Execute ``runs`` (plan order), up to ``parallel`` at once; ``on_done(run, result, seconds)`` for
    each finished run, in the order they finish. Returns the ids of the runs that failed (a failing run,
    a ``RuntimeError`` from a CLI, never stops the others; any other exception stops the suite once the
    runs in flight have finished)."""
    if parallel < 1:
        raise ValueError(f"--parallel must be >= 1, got {parallel}")
    bad = record_all(suite, runs)
    failures = [r.run_id for r in runs if r.task in bad]
    pending = [r for r in runs if r.task not in bad]
    deps = waits_for(pending)
    ended: set[str] = set()

    def timed(run: Run) -> tuple[dict, float]:
        t0 = time.perf_counter()
        return suite.execute(run), time.perf_counter() - t0

    running: dict[Future, Run] = {}
    with ThreadPoolExecutor(max_workers=parallel, thread_name_prefix="suite-run") as pool:
        while pending or running:
            for run in [r for r in pending if r.run_id not in deps or deps[r.run_id] in ended]:
                if len(running) >= parallel:
                    break
                pending.remove(run)
                logger.info("%s: started (%d of at most %d in flight)", run.run_id, len(running) + 1, parallel)
                running[pool.submit(timed, run)] = run
            if not running:  # cannot happen: a run waits only for an earlier run, which has no wait itself
                raise RuntimeError(f"runs waiting for runs that never start: {[r.run_id for r in pending]}")
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in done:
                run = running.pop(future)
                ended.add(run.run_id)
                try:
                    result, seconds = future.result()
                except RuntimeError as e:
                    logger.error("%s failed: %s", run.run_id, e)
                    failures.append(run.run_id)
                    continue
                if on_done is not None:
                    on_done(run, result, seconds)
    return failures
