"""Lipschitz layer/network: the infinity-norm bound holds on random pairs and is not vacuous."""

import pytest
import torch
import torch.nn.functional as F

from lerobot_histat.tokenizers.lipschitz import LipschitzLinear, LipschitzMLP, inverse_softplus


def _ratios(f, d_in: int, n_pairs: int = 4000, scale: float = 1.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(n_pairs, d_in, generator=g) * scale
    y = x + torch.randn(n_pairs, d_in, generator=g) * torch.rand(n_pairs, 1, generator=g) * scale
    with torch.no_grad():
        return (f(x) - f(y)).abs().amax(1) / (x - y).abs().amax(1)


@pytest.mark.parametrize("mode", ["paper", "liu"])
def test_linear_bound_holds_and_is_attained(mode):
    torch.manual_seed(0)
    layer = LipschitzLinear(32, 24, mode=mode, c_init=0.7)
    bound = float(layer.lipschitz_bound().detach())
    assert bound == pytest.approx(0.7, rel=1e-5)
    ratios = _ratios(layer, 32)
    assert ratios.max() <= bound * (1 + 1e-5)
    # Attained: the difference sign(W'_i) realises the row's absolute sum exactly (== bound in paper
    # mode; the rows of the default init all have sums > 0.7, so liu mode clamps them to 0.7 too).
    w = layer.normalized_weight().detach()
    i = int(w.abs().sum(1).argmax())
    x = torch.zeros(1, 32)
    d = torch.sign(w[i])[None] * 0.1
    with torch.no_grad():
        attained = float((layer(x + d) - layer(x)).abs().amax() / d.abs().amax())
    assert attained == pytest.approx(bound, rel=1e-4)


def test_unnormalised_layer_violates_the_bound():
    torch.manual_seed(0)
    layer = LipschitzLinear(64, 64, c_init=0.5)
    raw = lambda x: F.linear(x, layer.weight, layer.bias)  # noqa: E731 - same weights, no rescaling
    assert _ratios(raw, 64).max() > 2 * float(layer.lipschitz_bound().detach())
    assert _ratios(layer, 64).max() <= float(layer.lipschitz_bound().detach()) * (1 + 1e-5)


def test_paper_mode_rows_have_exact_abs_sum_and_liu_mode_only_shrinks():
    torch.manual_seed(0)
    paper = LipschitzLinear(16, 8, mode="paper", c_init=2.0)
    assert torch.allclose(paper.normalized_weight().abs().sum(1), torch.full((8,), 2.0), atol=1e-5)
    liu = LipschitzLinear(16, 8, mode="liu", c_init=100.0)  # bound far above every row sum
    assert torch.allclose(liu.normalized_weight(), liu.weight)


def test_default_init_is_liu_max_row_sum_not_one():
    torch.manual_seed(0)
    layer = LipschitzLinear(128, 208)
    max_row = float(layer.weight.detach().abs().sum(1).max())
    assert float(layer.lipschitz_bound().detach()) == pytest.approx(max_row, rel=1e-5)
    assert max_row > 3.0  # so c = 1 (softplus 1.31) would have shrunk the map
    assert F.softplus(torch.tensor(inverse_softplus(50.0))).item() == pytest.approx(50.0, rel=1e-6)


@pytest.mark.parametrize("final", [None, "sigmoid"])
def test_mlp_bound_is_product_and_holds(final):
    torch.manual_seed(0)
    net = LipschitzMLP([16, 32, 32, 8], hidden_activation="relu", final_activation=final, c_init=1.5)
    bound = float(net.lipschitz_bound().detach())
    assert bound == pytest.approx(1.5 ** 3, rel=1e-5)
    ratios = _ratios(net, 16, scale=0.5)
    assert ratios.max() <= bound * (1 + 1e-5)


def test_mlp_bound_is_attained_by_aligned_weights():
    # Square identity weights (rows of abs sum 1 -> scaled to softplus(c)) and positive inputs pass
    # ReLU untouched, so the network is exactly bound * x: the product bound is tight, not vacuous.
    net = LipschitzMLP([8, 8, 8, 8], c_init=1.5)
    with torch.no_grad():
        for layer in net.layers:
            layer.weight.copy_(torch.eye(8))
            layer.bias.zero_()
        x = torch.rand(100, 8) + 0.1
        y = x + 0.05 * torch.rand(100, 8)
        ratio = (net(x) - net(y)).abs().amax(1) / (x - y).abs().amax(1)
    assert torch.allclose(ratio, torch.full_like(ratio, float(net.lipschitz_bound().detach())), rtol=1e-4)


def test_regulariser_gradient_reaches_every_c_and_gelu_is_refused():
    net = LipschitzMLP([8, 8, 8])
    net.lipschitz_bound().backward()
    assert all(layer.c.grad is not None and layer.c.grad.abs() > 0 for layer in net.layers)
    with pytest.raises(ValueError, match="not 1-Lipschitz"):
        LipschitzMLP([8, 8], hidden_activation="gelu", final_activation="gelu")
    with pytest.raises(ValueError, match="Lipschitz mode"):
        LipschitzLinear(4, 4, mode="spectral")
