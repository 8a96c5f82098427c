"""The option files in configs/ only name options that exist (a typo would fail at the user's run), for
the policy type each file names, and say what the paper's settings are."""

from pathlib import Path

import draccus
import pytest

import lerobot_policy_icrt_histat  # noqa: F401  (registers icrt_histat and act_histat)

CONFIG_DIR = Path(__file__).parents[1] / "configs"
CONFIGS = sorted(CONFIG_DIR.glob("*.args"))
NOT_POLICY_FIELDS = ("--policy.type=", "--policy.device=", "--policy.push_to_hub=")


def _own_options(path: Path) -> list[str]:
    return [ln.strip() for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]


def _options(path: Path) -> list[str]:
    """A file without ``--policy.type`` is an overlay (e.g. ``icrt_histat_cpu_lift.args``): it is used after
    the file its name extends (``icrt_histat_cpu.args``), so it is checked on top of that one."""
    opts = _own_options(path)
    if any(o.startswith("--policy.type=") for o in opts):
        return opts
    base = path.with_name(path.stem.rsplit("_", 1)[0] + ".args")
    assert base.is_file(), f"{path.name} names no --policy.type and extends no file ({base.name} is missing)"
    return _options(base) + opts


def _policy_type(opts: list[str]) -> str:
    types = [o.split("=", 1)[1] for o in opts if o.startswith("--policy.type=")]
    assert len(types) == 1, f"expected one --policy.type, got {types}"
    return types[0]


def _parse(path: Path):
    from lerobot.configs.policies import PreTrainedConfig

    opts = _options(path)
    policy_args = [o.replace("--policy.", "--", 1) for o in opts
                   if o.startswith("--policy.") and not o.startswith(NOT_POLICY_FIELDS)]
    cfg_cls = PreTrainedConfig.get_choice_class(_policy_type(opts))
    return draccus.parse(config_class=cfg_cls, args=policy_args), policy_args


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_policy_options_parse(path):
    cfg, policy_args = _parse(path)
    assert path.name.startswith(cfg.type + "_"), f"{path.name} configures {cfg.type}; name it {cfg.type}_*.args"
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


def test_paper_maniskill_setting_is_act_with_histat():
    """Table "ManiSkill" is ACT + tokenizer: S = 30 is ACT's chunk_size, 30k iterations (IV-A)."""
    cfg, _ = _parse(CONFIG_DIR / "act_histat_paper_maniskill.args")
    assert cfg.type == "act_histat" and cfg.tokenizer.type == "histat"
    assert cfg.chunk_size == 30 and cfg.n_action_steps <= cfg.chunk_size
    assert (cfg.tokenizer.latent_dim, cfg.tokenizer.n_sub_codes, cfg.tokenizer.n_codes) == (208, 64, 16)
    assert (cfg.tokenizer.lambda_vq, cfg.tokenizer.lambda_temp) == (0.25, 0.02)
    assert "--steps=30000" in _options(CONFIG_DIR / "act_histat_paper_maniskill.args")
    assert not (CONFIG_DIR / "icrt_histat_paper_maniskill.args").exists()


def test_paper_robocasa_setting_is_icrt_with_s16():
    cfg, _ = _parse(CONFIG_DIR / "icrt_histat_paper_robocasa.args")
    assert cfg.type == "icrt_histat" and cfg.tokenizer.type == "histat" and cfg.chunk_size == 16
    assert "--steps=500000" in _options(CONFIG_DIR / "icrt_histat_paper_robocasa.args")


def test_readme_lists_every_option_file():
    readme = (CONFIG_DIR / "README.md").read_text()
    for path in CONFIGS:
        assert f"`{path.name}`" in readme, f"configs/README.md does not describe {path.name}"


def test_the_demo_reads_its_training_options_from_the_configs():
    """examples/demo.sh takes steps, batch and tokenizer from configs/icrt_histat_cpu*.args, so the two
    cannot disagree; the knobs only override them."""
    import re

    repo = Path(__file__).resolve().parents[1]
    demo = (repo / "examples" / "demo.sh").read_text()
    assert "configs/icrt_histat_cpu.args" in demo and "configs/icrt_histat_cpu_lift.args" in demo
    for knob, key in [("DEMO_STEPS", "--steps"), ("DEMO_BATCH", "--batch_size"),
                      ("DEMO_TOKENIZER", "--policy.tokenizer.type")]:
        assert re.search(rf"\$\{{{knob}:-\$\(arg {re.escape(key)}\)\}}", demo), knob
    assert not re.search(r"DEMO_STEPS:-\d", demo), "a hard-coded step count in demo.sh would drift from the configs"
