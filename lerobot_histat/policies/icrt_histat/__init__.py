"""LeRobot policy type ``icrt_histat``: the ICRT in-context policy with a pluggable action tokenizer."""

from lerobot_histat.policies.icrt_histat.configuration_icrt_histat import ICRTHistatConfig
from lerobot_histat.policies.icrt_histat.modeling_icrt_histat import ICRTHistatPolicy
from lerobot_histat.policies.icrt_histat.processor_icrt_histat import make_icrt_histat_pre_post_processors

__all__ = ["ICRTHistatConfig", "ICRTHistatPolicy", "make_icrt_histat_pre_post_processors"]
