"""Expert rollouts in worker processes (``--num_workers``); the main process stays the only writer.

Each worker builds one :class:`~lerobot_histat.datasets.recording.task_recorder.TaskRecorder` per task
(the first task's when it starts, the others on their first seed) and answers a seed with
``(success, frames)``: the frames that :meth:`TaskRecorder.rollout` gives to ``add_frame`` in the
in-process path. Workers are started with
``spawn``: the simulators (SAPIEN/ManiSkill, MuJoCo) are not fork-safe. They ignore SIGINT (the main
process handles Ctrl-C and shuts the pool down) and exit when the main process dies (``kill -9``), so an
interrupted recording leaves no orphaned simulators behind.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import pickle
import signal
import threading
import time
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

from lerobot.envs.configs import EnvConfig

from lerobot_histat.datasets.recording.config import RecordConfig
from lerobot_histat.datasets.recording.task_recorder import ExpertFactory, TaskRecorder

logger = logging.getLogger(__name__)

# -- worker side ------------------------------------------------------------------------------------------
_worker: dict = {}


def _exit_when_parent_dies(parent_pid: int) -> None:
    while True:
        time.sleep(0.5)
        if os.getppid() != parent_pid:
            os._exit(1)


def _init_worker(cfg: RecordConfig, env_cfgs: dict[str, EnvConfig], expert_factory: ExpertFactory | None,
                 parent_pid: int, torch_threads: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_exit_when_parent_dies, args=(parent_pid,), daemon=True).start()
    try:  # N workers x all-core intra-op pools oversubscribe the CPUs (ManiSkill's CPU sim uses torch)
        import torch

        torch.set_num_threads(torch_threads)
    except ImportError:
        pass
    _worker.update(cfg=cfg, env_cfgs=env_cfgs, expert_factory=expert_factory, recorders={})
    _recorder(next(iter(env_cfgs)))  # the first task's env is built while the main process opens the dataset


def _recorder(task: str) -> TaskRecorder:
    recorders: dict[str, TaskRecorder] = _worker["recorders"]
    if task not in recorders:
        recorders[task] = TaskRecorder(_worker["cfg"], _worker["env_cfgs"][task], _worker["expert_factory"])
    return recorders[task]


def _started() -> int:
    return os.getpid()


def _rollout_in_worker(task: str, seed: int) -> tuple[bool, list[dict]]:
    return _recorder(task).episode(seed)


# -- main side --------------------------------------------------------------------------------------------
def resolve_num_workers(cfg: RecordConfig, expert_factory: ExpertFactory | None, env_cfgs: list[EnvConfig],
                        episodes_needed: int) -> int:
    """Worker processes to use: ``cfg.num_workers`` (0 = ``os.cpu_count()``), at most one per episode still
    needed; 1 (the in-process path) when the expert factory or the configs cannot be sent to a worker."""
    wanted = cfg.num_workers or os.cpu_count() or 1
    workers = min(wanted, episodes_needed)
    if workers <= 1:
        return 1
    try:
        pickle.dumps((cfg, env_cfgs, expert_factory))
    except Exception as e:  # noqa: BLE001  (lambdas, closures, local classes: PicklingError/AttributeError/TypeError)
        logger.warning(
            "--num_workers=%d: the expert factory (or the env config) cannot be pickled for worker processes "
            "(%s); recording in this process with one worker. Pass a module-level function or a picklable "
            "object to use several workers.", wanted, e,
        )
        return 1
    return workers


class RolloutPool:
    """``num_workers`` spawned processes running expert rollouts: ``submit(task, seed)`` -> future of
    ``(success, frames)``."""

    def __init__(self, cfg: RecordConfig, env_cfgs: list[EnvConfig], expert_factory: ExpertFactory | None,
                 num_workers: int):
        self.num_workers = num_workers
        torch_threads = max(1, (os.cpu_count() or 1) // num_workers)
        self.executor = ProcessPoolExecutor(
            max_workers=num_workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(cfg, {str(c.task): c for c in env_cfgs}, expert_factory, os.getpid(), torch_threads),
        )
        for _ in range(num_workers):  # workers are spawned on demand: start them all now
            self.executor.submit(_started)

    def submit(self, task: str, seed: int) -> Future:
        return self.executor.submit(_rollout_in_worker, task, seed)

    @staticmethod
    def result(future: Future, task: str, seed: int) -> tuple[bool, list[dict]]:
        try:
            return future.result()
        except BrokenProcessPool as e:
            raise RuntimeError(
                f"a recording worker process died while running {task} seed {seed} (or could not start: see "
                "the log above); rerun with --num_workers=1 to run the expert in this process and see its error"
            ) from e

    def shutdown(self) -> None:
        """Cancel what has not started; wait for the rollouts that are running (their results are dropped)."""
        self.executor.shutdown(wait=True, cancel_futures=True)
