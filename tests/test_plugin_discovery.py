"""LeRobot finds our plugin by itself: ``register_third_party_plugins()`` in a fresh interpreter registers
both policy types (``icrt_histat``, ``act_histat``) and both env types.

The check runs in a subprocess so that nothing this pytest process imported (conftest, other tests)
can have registered our config classes already; the script also asserts that our modules are not
imported before discovery runs.
"""

from __future__ import annotations

import json
import subprocess
import sys

from _integration_common import subprocess_env

_SCRIPT = r"""
import importlib, importlib.metadata, json, logging, sys
logging.basicConfig(level=logging.INFO, stream=sys.stderr)

from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.configs import EnvConfig

out = {"preloaded": sorted(m for m in sys.modules if m.startswith(("lerobot_histat", "lerobot_policy_icrt")))}
out["policy_known_before"] = sorted({"icrt_histat", "act_histat"} & set(PreTrainedConfig.get_known_choices()))
out["dist_names"] = sorted({d.metadata.get("Name") for d in importlib.metadata.distributions()
                            if (d.metadata.get("Name") or "").startswith("lerobot_policy_")})

from lerobot.utils.import_utils import register_third_party_plugins
register_third_party_plugins()

from lerobot.policies.factory import get_policy_class
out["policies"] = sorted(PreTrainedConfig.get_known_choices())
out["envs"] = sorted(EnvConfig.get_known_choices())
for name in ("icrt_histat", "act_histat"):
    cls = get_policy_class(name)
    cfg_cls = PreTrainedConfig.get_choice_class(name)
    # The processor factory LeRobot resolves by naming convention (policies/factory.py).
    proc_mod = importlib.import_module(cfg_cls.__module__.replace("configuration_", "processor_"))
    out[name] = {"policy_class": f"{cls.__module__}.{cls.__qualname__}",
                 "config_class": f"{cfg_cls.__module__}.{cfg_cls.__qualname__}",
                 "has_processor_factory": callable(getattr(proc_mod, f"make_{name}_pre_post_processors", None))}
print("RESULT " + json.dumps(out))
"""


def _discover() -> dict:
    proc = subprocess.run(
        [sys.executable, "-c", _SCRIPT], capture_output=True, text=True, env=subprocess_env(), timeout=180
    )
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, (
        f"discovery script failed (rc={proc.returncode}):\n{proc.stderr[-5000:]}"
    )
    # register_third_party_plugins swallows import errors and only logs them; surface them here.
    assert "Could not import third-party plugin" not in proc.stderr, proc.stderr[-5000:]
    return json.loads(lines[-1][len("RESULT "):])


def test_register_third_party_plugins_finds_policy_and_envs():
    out = _discover()
    # Nothing of ours was loaded before discovery, so the registration below is LeRobot's doing.
    assert out["preloaded"] == [], out["preloaded"]
    assert out["policy_known_before"] == [], out["policy_known_before"]
    assert "lerobot_policy_icrt_histat" in out["dist_names"], out["dist_names"]

    for env_type in ("maniskill", "robosuite"):
        assert env_type in out["envs"], f"env type {env_type!r} not registered; known: {out['envs']}"
    for name, cls in (("icrt_histat", "ICRTHistat"), ("act_histat", "ACTHistat")):
        assert name in out["policies"], out["policies"]
        assert out[name]["policy_class"] == f"lerobot_histat.policies.{name}.modeling_{name}.{cls}Policy"
        assert out[name]["config_class"].endswith(f"configuration_{name}.{cls}Config")
        assert out[name]["has_processor_factory"] is True, name
