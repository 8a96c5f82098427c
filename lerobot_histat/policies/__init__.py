"""Policies: ``icrt_histat`` (ICRT + action tokenizer) and ``act_histat`` (ACT + action tokenizer), the
ICRT decoder and observation encoder, and the shared Hub model card builder (``model_card``).

Import-light: ``import lerobot_histat.policies.<type>`` registers that LeRobot policy type.
"""
