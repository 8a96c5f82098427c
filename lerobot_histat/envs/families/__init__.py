"""Task families: many tasks on one scene, told apart only by the prompt demonstration (in-context imitation)."""

from lerobot_histat.envs.families.cube_to_zone import CUBE_TO_ZONE, TaskFamily, TaskVariant
from lerobot_histat.envs.families.stack_order import STACK_ORDER, StackOrderFamily, StackOrderVariant

__all__ = ["CUBE_TO_ZONE", "STACK_ORDER", "StackOrderFamily", "StackOrderVariant", "TaskFamily", "TaskVariant"]
