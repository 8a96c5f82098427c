"""LeRobot env types for our simulators: ``--env.type=maniskill`` and ``--env.type=robosuite``.

Each module registers an ``EnvConfig`` subclass whose ``create_envs`` builds vectorised gym envs for
``lerobot-eval``, and offers ``make_single_env(cfg)`` that returns one LeRobot-convention gym env
(``agent_pos``, ``pixels/<camera>`` uint8 HWC, ``info['is_success']``, ``task_description``) for the
recorder and the scripted experts. What the two share (features, spaces, depth images, vector envs,
the end-of-episode rule) is in ``base.py``.
"""

from lerobot_histat.envs.base import make_single_env
from lerobot_histat.envs.maniskill import ManiSkillEnvConfig
from lerobot_histat.envs.robosuite import RobosuiteEnvConfig

__all__ = ["ManiSkillEnvConfig", "RobosuiteEnvConfig", "make_single_env"]
