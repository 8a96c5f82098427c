"""A fake env, its config and a zero-action policy for the in-context rollout loops
(``lerobot_histat.metrics.rollouts``), shared by the CubeToZone and StackOrder scoring tests. No simulator:
each seed plays a fixed sequence of per-step records, handed back in ``info`` by the family's ``info_of``."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch


class FakeEnv:
    """Plays a fixed per-seed sequence (``info_of(record)`` each step); truncates at the step limit like the
    package's envs."""

    def __init__(self, script: dict[int, list[np.ndarray]], limit: int, task_description: str,
                 info_of: Callable[[np.ndarray], dict]):
        self.script, self.limit, self.task_description, self.info_of = script, limit, task_description, info_of
        self.steps_taken = 0

    def _obs(self):
        return {"agent_pos": np.zeros(3, np.float32), "environment_state": np.zeros(4, np.float32)}

    def reset(self, seed=None):
        self.seq, self.t = self.script[seed], 0
        return self._obs(), {}

    def step(self, action):
        self.steps_taken += 1
        record = self.seq[min(self.t, len(self.seq) - 1)]
        self.t += 1
        return self._obs(), 0.0, False, self.t >= self.limit, {**self.info_of(record), "is_success": False}

    def close(self):
        pass


@dataclass
class FakeEnvConfig:
    task: str
    #: the task id -> its text (the family's ``variants[task].description``)
    describe: Callable[[str], str]
    #: a step's record -> the ``info`` keys the family's scoring reads
    info_of: Callable[[np.ndarray], dict]
    script: dict = field(default_factory=dict)
    episode_length: int = 5
    terminate_on_success: bool = True
    features: dict = field(default_factory=dict)
    features_map: dict = field(default_factory=dict)
    made: list = field(default_factory=list)

    def make_single_env(self, render_mode=None):
        assert not self.terminate_on_success, "the loops must build envs that run past success"
        env = FakeEnv(self.script, self.episode_length, self.describe(self.task), self.info_of)
        self.made.append(env)
        return env

    def get_env_processors(self):
        identity = lambda x: x  # noqa: E731
        return identity, identity


class ZeroPolicy(torch.nn.Module):
    """Zero actions; records the prompt task texts and task texts it was given and its seed at each reset."""

    def __init__(self):
        super().__init__()
        self.config = type("Cfg", (), {"prompt_task": None, "use_prompt": True, "seed": 1000})()
        self.prompt_tasks_seen: set = set()
        self.seeds_at_reset: list[int] = []
        self.tasks_seen: set = set()

    def reset(self):
        self.seeds_at_reset.append(self.config.seed)

    def select_action(self, batch):
        self.prompt_tasks_seen.add(self.config.prompt_task)
        self.tasks_seen.update(batch["task"])
        return torch.zeros(len(batch["task"]), 7)
