"""What our simulator env types share: the LeRobot observation convention, in one place.

Both ``--env.type=maniskill`` and ``--env.type=robosuite`` give ``agent_pos`` and ``environment_state``
(float32 vectors), ``pixels/<camera>`` (uint8 HxWx3, depth as ``<camera>_depth``, see
:func:`depth_to_uint8`), ``info["is_success"]`` and the env attributes lerobot-eval reads. The config
side (:class:`SimEnvConfigMixin`) declares the matching LeRobot features and builds the vector envs
of ``lerobot-eval``; the env side (:class:`SimEnv`) holds the spaces, the step limit and the end-of-
episode rule.

Nothing here imports a simulator: this module is imported when LeRobot discovers our plugin.
"""

from __future__ import annotations

import functools
import json
import os
from typing import Any

import gymnasium as gym
import numpy as np
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

from lerobot_histat.compat import EVAL_STEP_LIMIT_ATTRIBUTE

OBS_TYPES = ("state", "pixels_agent_pos")
#: when set, each episode that began with a seeded reset appends one JSON line to this file when it ends:
#: ``{"seed", "success", "length", "task"}`` (success at any step, steps taken). lerobot-eval's
#: eval_info.json keeps neither seeds nor lengths; the suite sets it for its evaluations.
EPISODE_LOG_ENV = "LEROBOT_HISTAT_EPISODE_LOG"


def check_choice(name: str, value: Any, choices) -> None:
    """``ValueError("unknown <name> ...; valid choices: ...")`` unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise ValueError(f"unknown {name} {value!r}; valid choices: {', '.join(map(str, choices))}")


def name_list(value: str | list[str]) -> list[str]:
    """A list option given as a list, or as the string ``"a,b"`` (``--env.camera_names=a,b``)."""
    if isinstance(value, str):
        return [v.strip() for v in value.split(",") if v.strip()]
    return list(value)


def import_simulator(module: str, distribution: str):
    """Import a simulator package (lazily: plugin discovery must stay cheap), or fail naming the fix."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise ImportError(
            f"{module} does not import ({e}); {distribution} is a dependency of lerobot-histat. Install the "
            "tested versions with `make setup` or `pip install -c constraints.txt -e .` in a checkout."
        ) from e


def depth_to_uint8(metres: np.ndarray, depth_max_m: float) -> np.ndarray:
    """Metric depth (HxW or HxWx1) -> uint8 HxWx3: ``[0, depth_max_m]`` mapped linearly onto 0..255
    (farther saturates at 255), the one channel repeated three times so that depth is stored as video and
    read by RGB backbones unchanged. ``metres = value / 255 * depth_max_m``."""
    metres = np.asarray(metres)  # computed in the caller's precision, so rounding matches it exactly
    scaled = np.clip(metres / depth_max_m, 0.0, 1.0) * 255.0
    d8 = np.rint(scaled).astype(np.uint8).reshape(metres.shape[0], metres.shape[1], 1)
    return np.ascontiguousarray(np.repeat(d8, 3, axis=-1))


class SimEnvConfigMixin:
    """Shared behaviour of our ``EnvConfig`` subclasses (put it before ``EnvConfig`` in the bases).

    The subclass declares the fields ``task``, ``fps``, ``episode_length``, ``obs_type``, ``camera_names``,
    ``use_depth``, ``observation_height``, ``observation_width``, ``render_mode``, ``features`` and
    ``features_map``, and the method ``make_single_env(render_mode)``.
    """

    @property
    def image_keys(self) -> list[str]:
        """Keys under ``pixels``: each camera, then ``<camera>_depth`` per camera when ``use_depth``
        (none for ``obs_type="state"``)."""
        if self.obs_type != "pixels_agent_pos":
            return []
        keys = list(self.camera_names)
        if self.use_depth:
            keys += [f"{cam}_depth" for cam in self.camera_names]
        return keys

    @property
    def image_shape(self) -> tuple[int, int, int]:
        return (self.observation_height, self.observation_width, 3)

    def declare_features(self, action_dim: int, agent_pos_dim: int, env_state_dim: int) -> None:
        """Fill ``features`` / ``features_map`` the way ``lerobot.envs.utils`` maps env observations
        onto policy inputs (``agent_pos`` -> ``observation.state``, ...)."""
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(agent_pos_dim,)),
            "environment_state": PolicyFeature(type=FeatureType.ENV, shape=(env_state_dim,)),
        }
        self.features_map = {ACTION: ACTION, "agent_pos": OBS_STATE, "environment_state": OBS_ENV_STATE}
        for key in self.image_keys:
            self.features[f"pixels/{key}"] = PolicyFeature(type=FeatureType.VISUAL, shape=self.image_shape)
            self.features_map[f"pixels/{key}"] = f"{OBS_IMAGES}.{key}"

    def create_envs(
        self, n_envs: int, use_async_envs: bool = False
    ) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        """``{<env type>: {0: VectorEnv}}``, the shape ``lerobot.envs.factory.make_env`` and lerobot-eval
        expect.

        Async only for several envs, as LeRobot's own ``EnvConfig.create_envs``; its workers start with
        ``forkserver`` so that they build their own simulator and GL contexts instead of inheriting them.
        """
        if n_envs < 1:
            raise ValueError(f"n_envs must be >= 1, got {n_envs}")
        # a partial of a module-level function: picklable for AsyncVectorEnv's worker processes
        fns = [functools.partial(make_single_env, self, self.render_mode) for _ in range(n_envs)]
        extra: dict[str, Any] = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}
        if use_async_envs and n_envs > 1:
            vec = gym.vector.AsyncVectorEnv(fns, context="forkserver", **extra)
        else:
            vec = gym.vector.SyncVectorEnv(fns, **extra)
        return {self.type: {0: vec}}


def make_single_env(cfg, render_mode: str | None = "rgb_array"):
    """One (non-vectorised) env of an env config of ours; module level so that vector-env workers can
    unpickle it."""
    return cfg.make_single_env(render_mode=render_mode)


class SimEnv(gym.Env):
    """Base of our LeRobot-convention envs: spaces, task attributes, step limit, end of episode.

    Subclasses implement ``reset``/``step``/``render``/``close`` and call :meth:`_end_of_step` once per step.
    """

    def __init__(self, cfg, task_description: str, render_mode: str | None, agent_pos_dim: int,
                 env_state_dim: int, action_space: gym.spaces.Box):
        super().__init__()
        self.cfg = cfg
        self.task = cfg.task
        self.task_description = task_description  # lerobot-eval passes it to the policy as the task text
        self.render_mode = render_mode
        self.metadata = {"render_modes": ["rgb_array"], "render_fps": cfg.fps}
        # lerobot-eval's rollout reads the step limit from this attribute (checked in tests/test_compat.py)
        setattr(self, EVAL_STEP_LIMIT_ATTRIBUTE, int(cfg.episode_length))
        self._elapsed = 0
        spaces: dict[str, gym.Space] = {
            "agent_pos": gym.spaces.Box(-np.inf, np.inf, (agent_pos_dim,), np.float32),
            "environment_state": gym.spaces.Box(-np.inf, np.inf, (env_state_dim,), np.float32),
        }
        if cfg.image_keys:
            spaces["pixels"] = gym.spaces.Dict(
                {k: gym.spaces.Box(0, 255, cfg.image_shape, np.uint8) for k in cfg.image_keys}
            )
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = action_space

    @property
    def step_limit(self) -> int:
        return getattr(self, EVAL_STEP_LIMIT_ATTRIBUTE)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """gym's seeding; remembers the episode's seed for :data:`EPISODE_LOG_ENV` (subclasses call it first)."""
        self._episode_seed = seed
        return super().reset(seed=seed, options=options)

    def _start_episode(self) -> None:
        self._elapsed = 0
        self._episode_success = False
        self._episode_logged = False

    def _end_of_step(self, success: bool, failed: bool = False) -> tuple[bool, bool]:
        """Count the step; ``(terminated, truncated)``: success ends the episode when the config says so
        (``terminate_on_success``), failure always does, and the step limit truncates it."""
        self._elapsed += 1
        terminated = (success and self.cfg.terminate_on_success) or failed
        truncated = self._elapsed >= self.step_limit and not terminated
        self._episode_success = getattr(self, "_episode_success", False) or bool(success)
        if terminated or truncated:
            self._log_episode()
        return terminated, truncated

    def _log_episode(self) -> None:
        path, seed = os.environ.get(EPISODE_LOG_ENV), getattr(self, "_episode_seed", None)
        if not path or seed is None or getattr(self, "_episode_logged", False):
            return  # unseeded (an autoreset after the episode lerobot-eval counts) or not asked for
        self._episode_logged = True
        line = json.dumps({"seed": int(seed), "success": self._episode_success, "length": self._elapsed,
                           "task": self.task})
        with open(path, "a", encoding="utf-8") as f:  # one short append per episode: vector-env workers share it
            f.write(line + "\n")
