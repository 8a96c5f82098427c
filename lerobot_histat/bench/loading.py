"""Loading a checkpoint as ``lerobot-eval`` does, for tools that roll it out themselves."""

from __future__ import annotations

__all__ = ["load_for_eval"]


def load_for_eval(path: str, device: str = "cpu"):
    """``(policy, preprocessor, postprocessor)`` of a checkpoint folder: the policy in eval mode with its own
    processors and LeRobot's device override, as lerobot-eval loads them (our policy types registered first, as
    LeRobot's plugin discovery does)."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    import lerobot_histat

    lerobot_histat.register()
    cfg = PreTrainedConfig.from_pretrained(path)
    cfg.device = device
    policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg)
    policy.eval()
    pre, post = make_pre_post_processors(cfg, pretrained_path=path,
                                         preprocessor_overrides={"device_processor": {"device": device}})
    return policy, pre, post
