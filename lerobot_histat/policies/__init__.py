"""Policies: ``icrt_histat`` (ICRT + action tokenizer), its decoder and observation encoder.

Import-light: ``import lerobot_histat.policies.icrt_histat`` registers the LeRobot policy type.
"""
