"""LeRobot policy type ``act_histat``: ACT with its cVAE action encoder replaced by an action tokenizer."""

from lerobot_histat.policies.act_histat.configuration_act_histat import ACTHistatConfig
from lerobot_histat.policies.act_histat.modeling_act_histat import ACTHistatPolicy
from lerobot_histat.policies.act_histat.processor_act_histat import make_act_histat_pre_post_processors

__all__ = ["ACTHistatConfig", "ACTHistatPolicy", "make_act_histat_pre_post_processors"]
