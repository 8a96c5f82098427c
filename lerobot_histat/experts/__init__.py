"""Scripted demonstrators that solve our simulated tasks from privileged state."""

from lerobot_histat.experts.base import ScriptedExpert, make_expert, register_expert, registered_experts

# Importing the modules registers their experts.
from lerobot_histat.experts import maniskill_experts, robosuite_experts  # noqa: E402,F401

__all__ = ["ScriptedExpert", "make_expert", "register_expert", "registered_experts"]
