"""LeRobot policy type ``icrt_histat``: the ICRT in-context policy with a pluggable action tokenizer."""

from lerobot_histat.policies.icrt_histat.configuration_icrt_histat import ICRTHistatConfig
from lerobot_histat.policies.icrt_histat.modeling_icrt_histat import ICRT, ICRTHistatPolicy
from lerobot_histat.policies.icrt_histat.processor_icrt_histat import (
    ICRTContextStep,
    ObservationMismatchError,
    find_context_step,
    make_icrt_histat_pre_post_processors,
    use_prompts,
)
from lerobot_histat.policies.icrt_histat.prompts import PromptLibrary

__all__ = [
    "ICRT",
    "ICRTContextStep",
    "ICRTHistatConfig",
    "ICRTHistatPolicy",
    "ObservationMismatchError",
    "PromptLibrary",
    "find_context_step",
    "make_icrt_histat_pre_post_processors",
    "use_prompts",
]
