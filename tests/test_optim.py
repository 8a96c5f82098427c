"""The fused AdamW preset: same arithmetic as torch's default AdamW loop, and what icrt_histat trains with."""

from __future__ import annotations

import torch
from lerobot.optim import AdamWConfig, OptimizerConfig

from lerobot_histat.policies.optim import FusedAdamWConfig


def _train(cfg: OptimizerConfig, steps: int = 5) -> list[torch.Tensor]:
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.GELU(), torch.nn.Linear(16, 3))
    groups = [{"params": list(net[0].parameters())}, {"params": list(net[2].parameters()), "lr": 3e-3}]
    opt = cfg.build(groups)
    x, y = torch.randn(32, 8), torch.randn(32, 3)
    for _ in range(steps):
        loss = (net(x) - y).pow(2).mean()
        loss.backward()
        opt.step()
        opt.zero_grad()
    return [p.detach().clone() for p in net.parameters()]


def test_fused_adamw_matches_the_default_loop():
    kw = dict(lr=1e-3, weight_decay=1e-2, grad_clip_norm=10.0)
    fused = FusedAdamWConfig(**kw)
    opt = fused.build([torch.nn.Parameter(torch.zeros(2))])
    assert opt.defaults["fused"] is True
    for a, b in zip(_train(fused), _train(AdamWConfig(**kw)), strict=True):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-5)


def test_fused_adamw_is_a_registered_choice_and_the_icrt_preset():
    from lerobot_histat.policies.icrt_histat import ICRTHistatConfig

    assert OptimizerConfig.get_choice_class("adamw_fused") is FusedAdamWConfig
    preset = ICRTHistatConfig().get_optimizer_preset()
    assert isinstance(preset, FusedAdamWConfig) and preset.fused
    # a generator of parameters works (the device check must not use it up)
    assert len(FusedAdamWConfig().build(p for p in [torch.nn.Parameter(torch.zeros(2))]).param_groups[0]["params"]) == 1
    # switched off: the default loop
    assert not FusedAdamWConfig(fused=False).build([torch.nn.Parameter(torch.zeros(2))]).defaults["fused"]
