"""One task's env and scripted expert, producing the frames of an episode."""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np
from lerobot.envs.configs import EnvConfig

from lerobot_histat.compat import EVAL_STEP_LIMIT_ATTRIBUTE
from lerobot_histat.datasets import features as ft
from lerobot_histat.datasets.recording.config import RecordConfig

#: ``(env_type, task) -> expert``; the recorder's default is our registry of scripted experts.
ExpertFactory = Callable[[str, str], object]


def default_expert_factory(env_type: str, task: str):
    from lerobot_histat.experts.base import make_expert

    return make_expert(env_type, task)


def task_env_config(env_cfg: EnvConfig, task: str) -> EnvConfig:
    """A copy of ``env_cfg`` for another task; the env config's own validation runs on it.

    Fields that the config derived from its task in ``__post_init__`` (e.g. ``episode_length=0`` ->
    the task's default, ``features``) are reset to their defaults so the new task derives its own.
    """
    cls = type(env_cfg)
    init_fields = [f for f in dataclasses.fields(env_cfg) if f.init]
    given = {f.name: getattr(env_cfg, f.name) for f in init_fields}
    given.pop("features", None)
    given.pop("features_map", None)

    def default(f: dataclasses.Field):
        if f.default is not dataclasses.MISSING:
            return f.default
        if f.default_factory is not dataclasses.MISSING:
            return f.default_factory()
        return dataclasses.MISSING

    for f in init_fields:
        if f.name in ("task", "features", "features_map") or default(f) is dataclasses.MISSING:
            continue
        if given[f.name] == default(f):
            continue
        try:  # does the config derive this value by itself from the default?
            probe = cls(**{**given, f.name: default(f)})
        except Exception:  # noqa: BLE001
            continue
        if getattr(probe, f.name) == given[f.name]:
            given[f.name] = default(f)
    given["task"] = task
    return cls(**given)


def robot_type_of(env_cfg: EnvConfig) -> str:
    for attr in ("robot", "robot_uids", "robot_type"):
        value = getattr(env_cfg, attr, None)
        if isinstance(value, str) and value:
            return value
    return env_cfg.type


def episode_limit(env_cfg: EnvConfig, env) -> int:
    limit = getattr(env_cfg, "episode_length", 0) or getattr(env, EVAL_STEP_LIMIT_ATTRIBUTE, 0)
    if not limit and getattr(env, "spec", None) is not None:
        limit = env.spec.max_episode_steps or 0
    return int(limit or 500)


def pad_environment_state(obs: dict, pad_to: int) -> dict:
    """``obs`` with ``environment_state`` zero-padded to ``pad_to`` values (``--env_state_pad_to``)."""
    if not pad_to or "environment_state" not in obs:
        return obs
    es = np.asarray(obs["environment_state"], dtype=np.float32)
    if es.shape[0] > pad_to:
        raise ValueError(
            f"environment_state has {es.shape[0]} values, more than --env_state_pad_to={pad_to}; "
            f"raise --env_state_pad_to to at least {es.shape[0]}"
        )
    return {**obs, "environment_state": np.pad(es, (0, pad_to - es.shape[0]))}


class TaskRecorder:
    """One task's env + expert, producing frames of successful episodes."""

    def __init__(self, cfg: RecordConfig, env_cfg: EnvConfig, expert_factory: ExpertFactory | None = None):
        self.cfg = cfg
        self.env_cfg = env_cfg
        self.env = env_cfg.make_single_env(render_mode=None)
        factory = expert_factory or default_expert_factory
        self.expert = factory(env_cfg.type, env_cfg.task)
        self.description: str = getattr(self.env, "task_description", None) or str(env_cfg.task)
        self.limit = episode_limit(env_cfg, self.env)
        obs, _ = self.env.reset(seed=cfg.seed)
        self.features = ft.features_from_observation(
            pad_environment_state(obs, cfg.env_state_pad_to),
            action_dim=int(np.prod(self.env.action_space.shape)),
            use_videos=cfg.use_videos,
            state_names=getattr(self.env, "agent_pos_names", None),
            env_state_names=None if cfg.env_state_pad_to else getattr(self.env, "environment_state_names", None),
            action_names=getattr(self.env, "action_names", None),
        )
        self.fps = int(env_cfg.fps)
        self.robot_type = robot_type_of(env_cfg)

    def rollout(self, seed: int, add_frame: Callable[[dict], None]) -> tuple[bool, int]:
        """Run one expert episode from ``env.reset(seed)``; frames go to ``add_frame``. (success, length)."""
        obs, info = self.env.reset(seed=seed)
        self.expert.reset(self.env, np.random.default_rng(seed))
        # its own stream (why: the expert's draws, and so a clean recording of this seed, stay as they were)
        noise_rng = np.random.default_rng([seed, 1])
        success, succeeded_at = False, None
        for t in range(self.limit):
            action = np.asarray(self.expert.act(self.env), dtype=np.float32).reshape(self.env.action_space.shape)
            frame = ft.observation_to_frame(pad_environment_state(obs, self.cfg.env_state_pad_to), self.features)
            frame["action"] = action.reshape(-1)
            frame["task"] = self.description
            add_frame(frame)
            obs, _reward, terminated, truncated, info = self.env.step(self.executed(action, noise_rng))
            success = bool(info.get("is_success", False))
            if succeeded_at is None:
                if success:
                    succeeded_at = t
                elif terminated or truncated:
                    return False, t + 1
            # after the first success the env says terminated at every successful step: only the count
            # (--after_success_steps) or the step limit end the episode, kept if it still succeeds
            if succeeded_at is not None and (t - succeeded_at >= self.cfg.after_success_steps or truncated):
                return success, t + 1
        return success, self.limit

    def executed(self, action: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The action sent to the env: the expert's, plus ``--action_noise`` on the arm (never the gripper)."""
        if not self.cfg.action_noise:
            return action
        flat = action.reshape(-1).copy()
        flat[:-1] += rng.normal(0.0, self.cfg.action_noise, size=flat.size - 1).astype(np.float32)
        low, high = self.env.action_space.low.reshape(-1), self.env.action_space.high.reshape(-1)
        return np.clip(flat, low, high).reshape(action.shape)

    def episode(self, seed: int) -> tuple[bool, list[dict]]:
        """:meth:`rollout` into a list: (success, the frames ``add_frame`` would have received)."""
        frames: list[dict] = []
        success, _length = self.rollout(seed, frames.append)
        return success, frames

    def close(self) -> None:
        self.env.close()
