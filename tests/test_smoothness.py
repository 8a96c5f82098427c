"""Least-energy smoothness: 0 for a straight constant-speed path, grows with jerkiness and with how
often a quantised path jumps, invariant to scale / rotation / embedding dimension, episodes not bridged."""

import math

import pytest
import torch

from lerobot_histat.metrics import least_energy_smoothness, tokenizer_smoothness
from lerobot_histat.tokenizers.histat import HiSTATConfig, HiSTATTokenizer


def _circle(n: int = 200, turns: float = 1.0) -> torch.Tensor:
    s = torch.linspace(0, 2 * math.pi * turns, n)
    return torch.stack([torch.cos(s), torch.sin(s), 0.1 * s], 1)


def _two_code_path(n: int, run: int, dim: int = 16, seed: int = 0) -> torch.Tensor:
    """A quantised path: two code vectors, switching every ``run`` steps."""
    codes = torch.randn(2, dim, generator=torch.Generator().manual_seed(seed))
    return codes[(torch.arange(n) // run) % 2]


def test_straight_line_scores_zero_and_jitter_scores_higher():
    t = torch.linspace(0, 1, 300, dtype=torch.float64)[:, None]
    v = torch.randn(1, 16, dtype=torch.float64)
    assert least_energy_smoothness(t * v) == pytest.approx(0.0, abs=1e-20)
    # Constant speed matters: the same straight line traversed with a changing speed costs energy
    # (z = t^3 v: d2 z = 6 t h^2 v, about 2e-8 here).
    assert least_energy_smoothness(t.pow(3) * v) > 1e-9
    smooth = least_energy_smoothness(_circle())
    g = torch.Generator().manual_seed(0)
    jittery = least_energy_smoothness(_circle() + 0.05 * torch.randn(200, 3, generator=g))
    noise = least_energy_smoothness(torch.randn(2000, 8, generator=g))
    assert 0 < smooth < 1e-4 < jittery < noise
    assert noise == pytest.approx(6.0, rel=0.1)  # i.i.d. noise: E||d2||^2 / E||z - mean||^2 = 6
    # A circle of radius r with step angle theta: ||d2 z|| = 2 r (1 - cos theta), spread r^2 per point.
    s = torch.linspace(0, 2 * math.pi, 101)[:-1]
    circle2d = 3.0 * torch.stack([torch.cos(s), torch.sin(s)], 1)
    theta = 2 * math.pi / 100
    expected = (2 * (1 - math.cos(theta))) ** 2 * 98 / 100  # 98 second differences over 100 points
    assert least_energy_smoothness(circle2d) == pytest.approx(expected, rel=1e-6)


def test_quantised_paths_score_by_how_often_they_jump():
    n = 300
    two_jumps = least_energy_smoothness(_two_code_path(n, run=100))
    every_other_step = least_energy_smoothness(_two_code_path(n, run=2))
    assert two_jumps < 0.1 < 3.0 < every_other_step
    # Monotone in the jump rate, and ~8 J / N for J jumps (equal time on each code, jumps >= 2 apart).
    scores = [least_energy_smoothness(_two_code_path(n, run=r)) for r in (150, 50, 10, 5, 2)]
    assert scores == sorted(scores)
    assert least_energy_smoothness(_two_code_path(n, run=10)) == pytest.approx(8 * 29 / n, rel=0.05)
    # The old form (sum ||d2||^2 / sum ||d1||^2) gave about 2 for every one of these.
    assert every_other_step > 20 * two_jumps


def test_scale_translation_rotation_and_dimension_invariance():
    g = torch.Generator().manual_seed(1)
    z = _circle() + 0.02 * torch.randn(200, 3, generator=g)
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=g))
    ref = least_energy_smoothness(z)
    assert least_energy_smoothness(37.0 * z) == pytest.approx(ref, rel=1e-6)
    assert least_energy_smoothness(z @ q + 5.0) == pytest.approx(ref, rel=1e-6)
    # Embedding dimension: orthonormal map into 24-d, extra constant dims, repeated dims.
    wide, _ = torch.linalg.qr(torch.randn(24, 3, generator=g, dtype=torch.float64))
    assert least_energy_smoothness(z.double() @ wide.T) == pytest.approx(ref, rel=1e-6)
    constant_dims = torch.full((200, 5), 2.0)
    assert least_energy_smoothness(torch.cat([z, constant_dims], 1)) == pytest.approx(ref, rel=1e-6)
    assert least_energy_smoothness(torch.cat([z, z], 1)) == pytest.approx(ref, rel=1e-6)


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
    assert 0.0 <= score <= 16.0
    # The same as scoring the embeddings of each episode by hand: episodes encoded and scored apart.
    tok.eval()
    with torch.no_grad():
        emb = torch.cat([tok.encode(actions[None, :70])[0], tok.encode(actions[None, 70:100])[0]])
    assert score == pytest.approx(least_energy_smoothness(emb, ep[:100]), rel=1e-9)
    tok.train()
    assert tok.training  # restores the mode it found


def test_lipvq_form_is_the_unnormalised_second_difference_energy():
    """LipVQ-VAE's form: sum ||z[t+1] - 2 z[t] + z[t-1]||^2 per episode, scale-dependent, never bridged."""
    from lerobot_histat.metrics import lipvq_smoothness

    z = torch.tensor([[0.0], [1.0], [4.0], [9.0]])  # t^2: second difference 2 everywhere
    assert lipvq_smoothness(z) == pytest.approx(2 * 2.0**2)
    assert lipvq_smoothness(3 * z) == pytest.approx(9 * lipvq_smoothness(z))  # no normalisation
    line = torch.linspace(0, 1, 50)[:, None] * torch.randn(1, 4)
    assert lipvq_smoothness(line) == pytest.approx(0.0, abs=1e-10)
    # two straight episodes joined by a jump: zero when the boundary is not bridged
    two = torch.cat([line, line + 5.0])
    ep = torch.cat([torch.zeros(50), torch.ones(50)]).long()
    assert lipvq_smoothness(two, ep) == pytest.approx(0.0, abs=1e-10)
    assert lipvq_smoothness(two) > 1.0
    with pytest.raises(ValueError, match="at least 3"):
        lipvq_smoothness(torch.zeros(2, 3))
