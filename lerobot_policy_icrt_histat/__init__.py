"""Plugin entry point. LeRobot's ``register_third_party_plugins()`` imports every installed
distribution whose name starts with ``lerobot_policy_`` as a module of that exact name; importing this
module registers the ``icrt_histat`` and ``act_histat`` policies and our env types with LeRobot's config
registries."""

from lerobot_histat import register as _register

_register()

from lerobot_histat.policies.act_histat import (  # noqa: E402,F401
    ACTHistatConfig,
    ACTHistatPolicy,
    make_act_histat_pre_post_processors,
)
from lerobot_histat.policies.icrt_histat import (  # noqa: E402,F401
    ICRTHistatConfig,
    ICRTHistatPolicy,
    make_icrt_histat_pre_post_processors,
)
