"""LeRobot env types for our simulators: ``--env.type=maniskill`` and ``--env.type=robosuite``.

Each module registers an ``EnvConfig`` subclass whose ``create_envs`` builds vectorised gym envs for
``lerobot-eval``, and offers ``make_single_env(cfg)`` that returns one LeRobot-convention gym env
(``agent_pos``, ``pixels/<camera>`` uint8 HWC, ``info['is_success']``, ``task_description``) for the
recorder and the scripted experts.
"""

from lerobot_histat.envs.maniskill import ManiSkillEnvConfig  # noqa: F401
from lerobot_histat.envs.robosuite import RobosuiteEnvConfig  # noqa: F401


def make_single_env(cfg, render_mode: str | None = "rgb_array"):
    """One (non-vectorised) env for an env config of ours."""
    return cfg.make_single_env(render_mode=render_mode)
