"""``record_dataset``: successful expert episodes for each task into one dataset root."""

from __future__ import annotations

import logging
import time

from lerobot_histat.datasets import features as ft
from lerobot_histat.datasets.recording.compaction import compact_dataset, recover_compaction
from lerobot_histat.datasets.recording.config import RecordConfig, TaskReport
from lerobot_histat.datasets.recording.dataset_root import (
    DatasetMismatchError,
    check_compatible,
    episodes_per_task,
    inspect_root,
)
from lerobot_histat.datasets.recording.repair import recover_interrupted
from lerobot_histat.datasets.recording.seeds import load_sidecar, next_seed, save_sidecar
from lerobot_histat.datasets.recording.task_recorder import ExpertFactory, TaskRecorder, task_env_config
from lerobot_histat.datasets.recording.writer import DatasetHandle

logger = logging.getLogger(__name__)


def record_dataset(cfg: RecordConfig, expert_factory: ExpertFactory | None = None) -> list[TaskReport]:
    """Record ``cfg.num_episodes`` successful expert episodes for each task into ``cfg.root``.

    ``expert_factory(env_type, task)`` gives each task's expert (default: our scripted experts).
    """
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
        handle = DatasetHandle(cfg, first.features, first.fps, first.robot_type)
        reports = []
        try:
            existing = episodes_per_task(root)
            sidecar = load_sidecar(root)
            for rec in recorders:
                reports.append(record_task(cfg, rec, handle, sidecar, existing.get(rec.description, 0), tqdm))
        finally:
            handle.close()
    finally:
        for rec in recorders:
            rec.close()
    if cfg.compact and all(r.total >= cfg.num_episodes for r in reports):
        compact_dataset(root)
    return reports


def record_task(cfg: RecordConfig, rec: TaskRecorder, handle: DatasetHandle, sidecar: dict, existing: int,
                tqdm) -> TaskReport:
    """Attempts of one task until it has ``cfg.num_episodes`` episodes (or the attempt budget is spent)."""
    root = handle.root
    task_state = sidecar["tasks"].setdefault(str(rec.env_cfg.task), {"attempts": 0, "seeds_tried": []})
    report = TaskReport(task=str(rec.env_cfg.task), description=rec.description, existing=existing)
    t0 = time.perf_counter()
    bar = tqdm(total=cfg.num_episodes, initial=min(existing, cfg.num_episodes), desc=f"{report.task} episodes",
               unit="ep", dynamic_ncols=True)
    try:
        while report.total < cfg.num_episodes:
            if report.attempts >= cfg.attempt_budget:
                logger.error(
                    "%s: gave up after %d attempts in this run (%d successes); raise --max_attempts or check the expert",
                    report.task, report.attempts, report.recorded,
                )
                break
            seed = next_seed(task_state, cfg.seed)
            save_sidecar(root, sidecar)  # the seed counts as used before the attempt runs
            report.attempts += 1
            success, length = rec.rollout(seed, handle.ds.add_frame)
            if success:
                handle.save_episode()
                task_state.setdefault("successful_seeds", []).append(seed)
                report.recorded += 1
                report.frames += length
                bar.update(1)
            else:
                handle.ds.clear_episode_buffer()
                task_state.setdefault("failed_seeds", []).append(seed)
                report.failures += 1
            save_sidecar(root, sidecar)
            bar.set_postfix(attempts=report.attempts, successes=report.recorded, failures=report.failures)
    finally:
        bar.close()
        report.seconds = time.perf_counter() - t0
    return report
