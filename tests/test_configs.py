"""The option files in configs/ only name options that exist (a typo would fail at the user's run)."""

from pathlib import Path

import draccus
import pytest

from lerobot_histat.policies.icrt_histat import ICRTHistatConfig

CONFIGS = sorted((Path(__file__).parents[1] / "configs").glob("*.args"))


def _options(path: Path) -> list[str]:
    return [ln.strip() for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_policy_options_parse(path):
    opts = _options(path)
    assert "--policy.type=icrt_histat" in opts
    policy_args = [o.replace("--policy.", "--", 1) for o in opts
                   if o.startswith("--policy.") and not o.startswith(("--policy.type=", "--policy.device=",
                                                                      "--policy.push_to_hub="))]
    cfg = draccus.parse(config_class=ICRTHistatConfig, args=policy_args)
    for o in policy_args:
        key, value = o[2:].split("=", 1)
        obj = cfg
        for part in key.split(".")[:-1]:
            obj = getattr(obj, part)
        attr = key.split(".")[-1]
        got = obj.type if attr == "type" else getattr(obj, attr)
        assert str(got).lower() == value.lower() or float(got) == float(value), (key, got, value)


def test_train_options_are_lerobot_train_fields():
    from dataclasses import fields

    from lerobot.configs.train import TrainPipelineConfig

    names = {f.name for f in fields(TrainPipelineConfig)} | {"policy", "dataset", "wandb"}
    for path in CONFIGS:
        for o in _options(path):
            top = o[2:].split("=", 1)[0].split(".")[0]
            assert top in names, f"{path.name}: {o} is not a lerobot-train option"
