"""Interface of the scripted demonstrators.

An expert solves one simulated task from privileged simulator state (object poses), which it reads
from the *unwrapped* simulator env it is given, never from the policy observation. Experts are
randomised per episode (speeds, approach offsets) through the ``rng`` handed to ``reset`` so that
recorded demonstrations differ from one another.
"""

from __future__ import annotations

import abc

import numpy as np


class ScriptedExpert(abc.ABC):
    #: (env_type, task) pairs this expert solves, e.g. ("maniskill", "PickCube-v1").
    tasks: tuple[tuple[str, str], ...] = ()

    @abc.abstractmethod
    def reset(self, env, rng: np.random.Generator) -> None:
        """Called right after ``env.reset(seed=...)``; ``env`` is our LeRobot-convention gym env."""

    @abc.abstractmethod
    def act(self, env) -> np.ndarray:
        """Next action (float32, shape ``env.action_space.shape``) for the env's current state."""


# Filled by @register_expert. Importing this module runs the package ``__init__`` first, which imports
# every expert module, so the registry is complete before any caller can use the functions below; they
# need not import the package back, which would be an import cycle.
_EXPERTS: dict[tuple[str, str], type[ScriptedExpert]] = {}


def register_expert(cls: type[ScriptedExpert]) -> type[ScriptedExpert]:
    """Class decorator: make ``cls`` the expert of each of its ``tasks``."""
    for key in cls.tasks:
        _EXPERTS[key] = cls
    return cls


def registered_experts() -> list[tuple[str, str]]:
    """The ``(env_type, task)`` pairs that have a scripted expert, sorted."""
    return sorted(_EXPERTS)


def make_expert(env_type: str, task: str, **kwargs) -> ScriptedExpert:
    """A new expert for ``(env_type, task)``; ``kwargs`` go to its constructor."""
    try:
        return _EXPERTS[(env_type, task)](**kwargs)
    except KeyError:
        known = ", ".join(f"{e}:{t}" for e, t in registered_experts())
        raise ValueError(
            f"no scripted expert for env type {env_type!r}, task {task!r}; experts exist for: {known}. "
            "For other tasks, bring your own demonstrations (lerobot-histat-convert for HDF5 files)."
        ) from None
