"""``record_dataset``: successful expert episodes for each task into one dataset root."""

from __future__ import annotations

import logging
import time
from collections import deque
from concurrent.futures import Future

from lerobot_histat import compat
from lerobot_histat.datasets import features as ft
from lerobot_histat.datasets.recording.compaction import compact_dataset, recover_compaction
from lerobot_histat.datasets.recording.config import RecordConfig, TaskReport
from lerobot_histat.datasets.recording.dataset_root import (
    DatasetMismatchError,
    check_compatible,
    episodes_per_task,
    inspect_root,
)
from lerobot_histat.datasets.recording.parallel import RolloutPool, resolve_num_workers
from lerobot_histat.datasets.recording.repair import recover_interrupted
from lerobot_histat.datasets.recording.seeds import load_sidecar, next_seed, save_sidecar
from lerobot_histat.datasets.recording.task_recorder import ExpertFactory, TaskRecorder, task_env_config
from lerobot_histat.datasets.recording.writer import DatasetHandle

logger = logging.getLogger(__name__)


def record_dataset(cfg: RecordConfig, expert_factory: ExpertFactory | None = None) -> list[TaskReport]:
    """Record ``cfg.num_episodes`` successful expert episodes for each task into ``cfg.root``.

    ``expert_factory(env_type, task)`` gives each task's expert (default: our scripted experts). With
    ``cfg.num_workers`` > 1 it is pickled to the worker processes (spawned: it must be importable there, e.g.
    a module-level function or an instance of a module-level class); one that cannot be pickled (a lambda, a
    closure) makes the recording fall back to one worker (in this process) with a logged warning. Spawned
    workers re-import the calling script: a script calling this needs ``if __name__ == "__main__":``.
    """
    # LeRobot rewrites info.json/stats.json in place after every episode; a kill -9 mid-write would leave
    # an empty info.json, so the recording's metadata writes go through tmp + rename.
    with compat.atomic_metadata_writes():
        return _record_dataset(cfg, expert_factory)


def _record_dataset(cfg: RecordConfig, expert_factory: ExpertFactory | None) -> list[TaskReport]:
    from tqdm.auto import tqdm

    root = cfg.root_path
    recover_compaction(root)
    tasks = cfg.tasks
    env_cfgs = [cfg.env if t == cfg.env.task else task_env_config(cfg.env, t) for t in tasks]
    state = inspect_root(root)  # refuses non-dataset folders before any env is built

    recorders: list[TaskRecorder] = []
    try:
        for env_cfg in env_cfgs:
            recorders.append(TaskRecorder(cfg, env_cfg, expert_factory))
        first = recorders[0]
        for rec in recorders[1:]:
            diffs = ft.feature_differences(first.features, rec.features, (first.env_cfg.task, rec.env_cfg.task))
            if diffs or rec.fps != first.fps:
                raise DatasetMismatchError(
                    f"tasks {first.env_cfg.task!r} and {rec.env_cfg.task!r} give different dataset features "
                    f"and cannot share one dataset: {diffs or [f'fps {first.fps} vs {rec.fps}']}. "
                    "Use --env_state_pad_to=N if only environment_state sizes differ, or separate roots."
                )
        if state == "dataset":
            check_compatible(root, first.features, first.fps, first.robot_type)
            recover_interrupted(root)  # only once we know the dataset is ours to append to
        existing = episodes_per_task(root)
        needed = max(cfg.num_episodes - existing.get(rec.description, 0) for rec in recorders)
        num_workers = resolve_num_workers(cfg, expert_factory, env_cfgs, needed)
        # started before the dataset is opened: the workers' start-up (imports, env) overlaps it
        pool = RolloutPool(cfg, env_cfgs, expert_factory, num_workers) if num_workers > 1 else None
        reports = []
        try:
            handle = DatasetHandle(cfg, first.features, first.fps, first.robot_type)
        except BaseException:
            if pool is not None:
                pool.shutdown()
            raise
        try:
            sidecar = load_sidecar(root)
            for rec in recorders:
                reports.append(record_task(cfg, rec, handle, sidecar, existing.get(rec.description, 0), tqdm, pool))
        finally:
            if pool is not None:
                pool.shutdown()
            handle.close()
    finally:
        for rec in recorders:
            rec.close()
    if cfg.compact and all(r.total >= cfg.num_episodes for r in reports):
        compact_dataset(root)
    return reports


def record_task(cfg: RecordConfig, rec: TaskRecorder, handle: DatasetHandle, sidecar: dict, existing: int,
                tqdm, pool: RolloutPool | None = None) -> TaskReport:
    """Attempts of one task until it has ``cfg.num_episodes`` episodes (or the attempt budget is spent).

    With a ``pool`` the rollouts run in its worker processes (see :func:`_record_task_parallel`), otherwise
    one after the other in this process, straight into the dataset.
    """
    task_state = sidecar["tasks"].setdefault(str(rec.env_cfg.task), {"attempts": 0, "seeds_tried": []})
    report = TaskReport(task=str(rec.env_cfg.task), description=rec.description, existing=existing)
    t0 = time.perf_counter()
    bar = tqdm(total=cfg.num_episodes, initial=min(existing, cfg.num_episodes), desc=f"{report.task} episodes",
               unit="ep", dynamic_ncols=True)
    try:
        if pool is None:
            _record_task_in_process(cfg, rec, handle, sidecar, task_state, report, bar)
        else:
            _record_task_parallel(cfg, handle, sidecar, task_state, report, bar, pool)
    finally:
        bar.close()
        report.seconds = time.perf_counter() - t0
    return report


def _gave_up(report: TaskReport) -> None:
    logger.error(
        "%s: gave up after %d attempts in this run (%d successes); raise --max_attempts or check the expert",
        report.task, report.attempts, report.recorded,
    )


def _outcome(handle: DatasetHandle, task_state: dict, report: TaskReport, seed: int, success: bool,
             length: int) -> None:
    """Save (success) or discard (failure) the episode in the dataset's buffer; count it."""
    if success:
        handle.save_episode()
        task_state.setdefault("successful_seeds", []).append(seed)
        report.recorded += 1
        report.frames += length
    else:
        handle.ds.clear_episode_buffer()
        task_state.setdefault("failed_seeds", []).append(seed)
        report.failures += 1


def _record_task_in_process(cfg: RecordConfig, rec: TaskRecorder, handle: DatasetHandle, sidecar: dict,
                            task_state: dict, report: TaskReport, bar) -> None:
    root = handle.root
    while report.total < cfg.num_episodes:
        if report.attempts >= cfg.attempt_budget:
            _gave_up(report)
            break
        seed = next_seed(task_state, cfg.seed)
        save_sidecar(root, sidecar)  # the seed counts as used before the attempt runs
        report.attempts += 1
        success, length = rec.rollout(seed, handle.ds.add_frame)
        _outcome(handle, task_state, report, seed, success, length)
        if success:
            bar.update(1)
        save_sidecar(root, sidecar)
        bar.set_postfix(attempts=report.attempts, successes=report.recorded, failures=report.failures)


def _record_task_parallel(cfg: RecordConfig, handle: DatasetHandle, sidecar: dict, task_state: dict,
                          report: TaskReport, bar, pool: RolloutPool) -> None:
    """Seeds go to the pool (about 2 per worker in flight, fewer when few episodes are missing); results
    are taken in seed order, so the saved episodes and their order are those of the in-process path.
    Seeds still in flight when the task has its episodes are dropped (they stay marked as tried)."""
    root = handle.root
    in_flight: deque[tuple[int, Future]] = deque()
    submitted = 0
    try:
        while report.total < cfg.num_episodes:
            missing = cfg.num_episodes - report.total
            cap = min(2 * pool.num_workers, max(pool.num_workers, missing))
            while len(in_flight) < cap and submitted < cfg.attempt_budget:
                seed = next_seed(task_state, cfg.seed)
                save_sidecar(root, sidecar)  # the seed counts as used before the attempt runs
                in_flight.append((seed, pool.submit(report.task, seed)))
                submitted += 1
            if not in_flight:
                _gave_up(report)
                break
            seed, future = in_flight.popleft()
            success, frames = pool.result(future, report.task, seed)
            report.attempts += 1
            for frame in frames if success else ():
                handle.ds.add_frame(frame)
            _outcome(handle, task_state, report, seed, success, len(frames))
            if success:
                bar.update(1)
            save_sidecar(root, sidecar)
            bar.set_postfix(attempts=report.attempts, successes=report.recorded, failures=report.failures)
    finally:
        for _seed, future in in_flight:
            future.cancel()  # the running ones finish in their worker; their results are not used
        if in_flight:
            logger.info("%s: dropped %d rollouts still in flight (seeds %s, kept as tried)", report.task,
                        len(in_flight), [s for s, _ in in_flight])
