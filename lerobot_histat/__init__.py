"""lerobot-histat: the HiST-AT action tokenizer and the ICRT in-context policy for LeRobot."""

from lerobot_histat.version import __version__

__all__ = ["__version__", "register"]


def register() -> None:
    """Register our LeRobot config choices (policies ``icrt_histat`` and ``act_histat``, env types
    ``maniskill`` and ``robosuite``). LeRobot calls this through its plugin discovery
    (``lerobot_policy_icrt_histat``)."""
    import lerobot_histat.envs  # noqa: F401
    import lerobot_histat.policies.act_histat  # noqa: F401
    import lerobot_histat.policies.icrt_histat  # noqa: F401
