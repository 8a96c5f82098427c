"""Least-energy smoothness: lower is smoother, scale invariant, episodes are not bridged."""

import math

import pytest
import torch

from lerobot_histat.metrics import least_energy_smoothness, tokenizer_smoothness
from lerobot_histat.tokenizers.histat import HiSTATConfig, HiSTATTokenizer


def _circle(n: int = 200, turns: float = 1.0) -> torch.Tensor:
    s = torch.linspace(0, 2 * math.pi * turns, n)
    return torch.stack([torch.cos(s), torch.sin(s), 0.1 * s], 1)


def test_straight_line_scores_zero_and_jitter_scores_higher():
    t = torch.linspace(0, 1, 300)[:, None]
    line = t * torch.randn(1, 16)
    assert least_energy_smoothness(line) == pytest.approx(0.0, abs=1e-9)
    smooth = least_energy_smoothness(_circle())
    g = torch.Generator().manual_seed(0)
    jittery = least_energy_smoothness(_circle() + 0.05 * torch.randn(200, 3, generator=g))
    noise = least_energy_smoothness(torch.randn(2000, 8, generator=g))
    assert 0 < smooth < 0.01 < jittery
    assert noise == pytest.approx(3.0, rel=0.1)  # i.i.d. noise: E||d2||^2 / E||d1||^2 = 6/2
    # The discrete energy tracks the squared turning angle per step for a constant-speed curve.
    s = torch.linspace(0, 2 * math.pi, 101)
    circle2d = torch.stack([torch.cos(s), torch.sin(s)], 1)
    step_angle = 2 * math.pi / 100
    assert least_energy_smoothness(circle2d) == pytest.approx(step_angle ** 2, rel=0.02)


def test_scale_translation_rotation_invariance():
    g = torch.Generator().manual_seed(1)
    z = _circle() + 0.02 * torch.randn(200, 3, generator=g)
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=g))
    ref = least_energy_smoothness(z)
    assert least_energy_smoothness(37.0 * z) == pytest.approx(ref, rel=1e-6)
    assert least_energy_smoothness(z @ q + 5.0) == pytest.approx(ref, rel=1e-6)


def test_episodes_are_not_bridged_and_bad_input_raises():
    t = torch.linspace(0, 1, 50)[:, None]
    two_lines = torch.cat([t * torch.ones(1, 4), 10 + t * -torch.ones(1, 4)])
    ep = torch.cat([torch.zeros(50), torch.ones(50)]).long()
    assert least_energy_smoothness(two_lines) > 0.01  # the jump between episodes counts...
    assert least_energy_smoothness(two_lines, ep) == pytest.approx(0.0, abs=1e-6)  # ...unless split
    assert least_energy_smoothness(torch.ones(10, 3)) == 0.0
    with pytest.raises(ValueError, match=r"\(N, D\)"):
        least_energy_smoothness(torch.randn(2, 10, 3))
    with pytest.raises(ValueError, match="episode_index"):
        least_energy_smoothness(torch.randn(10, 3), torch.zeros(9))


def test_tokenizer_smoothness_runs_on_histat():
    torch.manual_seed(0)
    tok = HiSTATTokenizer(HiSTATConfig(timestamp_mode="chunk"))
    s = torch.linspace(0, 1, 120)[:, None]
    actions = torch.cat([torch.sin(3 * s + k) for k in range(7)], 1)
    ep = (torch.arange(120) >= 70).long()
    score = tokenizer_smoothness(tok, actions, ep, n=100)
    assert 0.0 <= score <= 4.0
    assert tok.training  # restores the mode it found
