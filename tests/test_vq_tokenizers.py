"""HiST-AT, LipVQ-VAE, VQ-VAE and LFQ-VAE: gradient routing of every loss term, ablation switches,
decode/encode consistency, padding, codebook health and short training runs on synthetic data."""

from __future__ import annotations

import math

import pytest
import torch

from lerobot_histat.tokenizers import TokenizerInputError, make_tokenizer
from lerobot_histat.tokenizers.histat import HiSTATConfig, HiSTATTokenizer
from lerobot_histat.tokenizers.lfq import LFQConfig, LFQVAETokenizer
from lerobot_histat.tokenizers.lipvq import LipVQConfig, LipVQVAETokenizer
from lerobot_histat.tokenizers.quantize import LookupFreeQuantizer, VectorQuantizer
from lerobot_histat.tokenizers.vq import VQConfig, VQVAETokenizer

B, S, A = 4, 16, 7


def _batch(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, S, A, generator=g), torch.rand(B, S, generator=g)


def _grads(loss: torch.Tensor, params: list[torch.nn.Parameter]) -> float:
    """Total absolute gradient of ``loss`` on ``params`` (0 when unused)."""
    grads = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
    return sum(0.0 if g is None else float(g.abs().sum()) for g in grads)


def _params(module) -> list[torch.nn.Parameter]:
    return list(module.parameters())


# -- gradient routing ---------------------------------------------------------------------------------
def test_histat_gradient_routing():
    torch.manual_seed(0)
    tok = HiSTATTokenizer(HiSTATConfig(codebook_init="batch"))
    x, t = _batch()
    out = tok(x, t)
    enc, psi, omega = _params(tok.encoder), _params(tok.f_psi), _params(tok.f_omega)
    cb_z, cb_a = [tok.quant_z.codebook], [tok.quant_a.codebook]
    dec, tdec = _params(tok.decoder), _params(tok.temporal_decoder)
    L = out.losses
    # Reconstruction (straight-through at both levels) trains encoder, f_psi and f_omega.
    for group in (enc, psi, omega, dec):
        assert _grads(L["spat"], group) > 0
    for group in (enc, psi, omega, tdec):
        assert _grads(L["temp"], group) > 0  # temporal decoder reads Q^Z' = f_omega(Q^Z)
    # Codebook losses move only their codebook.
    assert _grads(L["codebook_z"], cb_z) > 0
    assert _grads(L["codebook_a"], cb_a) > 0
    for name, others in (("codebook_z", enc + psi + omega + cb_a), ("codebook_a", enc + psi + omega + cb_z)):
        assert _grads(L[name], others) == 0, name
    # Commitment losses move only the input side, never a codebook.
    assert _grads(L["commit_z"], enc + psi) > 0
    assert _grads(L["commit_a"], omega) > 0 and _grads(L["commit_a"], enc + psi) > 0
    for name in ("commit_z", "commit_a"):
        assert _grads(L[name], cb_z + cb_a) == 0, name
    assert _grads(L["commit_z"], omega) == 0
    # Regularisers: only the Lipschitz bounds.
    assert _grads(L["reg_z"], [tok.f_psi.layers[0].c]) > 0 and _grads(L["reg_a"], [tok.f_omega.layers[0].c]) > 0
    assert _grads(L["reg_z"], enc + cb_z) == 0


@pytest.mark.parametrize("cls,cfg", [(LipVQVAETokenizer, LipVQConfig), (VQVAETokenizer, VQConfig)])
def test_flat_vq_gradient_routing(cls, cfg):
    torch.manual_seed(0)
    tok = cls(cfg(n_codes=64, codebook_init="batch"))
    x, t = _batch()
    out = tok(x, t)
    enc, proj, cb = _params(tok.encoder), _params(tok.project), [tok.quantizer.codebook]
    L = out.losses
    assert _grads(L["spat"], enc) > 0 and _grads(L["spat"], proj) > 0  # straight-through
    assert _grads(L["codebook"], cb) > 0 and _grads(L["codebook"], enc + proj) == 0
    assert _grads(L["commit"], enc + proj) > 0 and _grads(L["commit"], cb) == 0
    if cls is LipVQVAETokenizer:
        assert _grads(L["spat"], [tok.f_psi.layers[0].c]) > 0
        assert _grads(L["reg"], [tok.f_psi.layers[0].c]) > 0


def test_lfq_gradient_routing_and_codes():
    torch.manual_seed(0)
    tok = LFQVAETokenizer(LFQConfig(n_bits=6))
    x, t = _batch()
    out = tok(x, t)
    enc, proj, dec = _params(tok.encoder), _params(tok.project), _params(tok.decoder)
    L = out.losses
    assert _grads(L["spat"], enc + proj) > 0  # straight-through through the sign
    for name in ("commit", "entropy"):
        assert _grads(L[name], enc + proj) > 0 and _grads(L[name], dec) == 0, name
    # Codes are the integers whose bits are the signs, and decode from them matches forward.
    q = LookupFreeQuantizer(6)
    idx = torch.arange(64)
    assert torch.equal(q(q.indices_to_codes(idx)).indices, idx)
    tok.eval()
    with torch.no_grad():
        out = tok(x, t)
        assert torch.allclose(tok.decode(out.codes), out.reconstruction, atol=1e-5)
        assert out.codes.max() < 64 and out.codes.min() >= 0


# -- ablation switches --------------------------------------------------------------------------------
ABLATIONS = [
    {},
    {"hierarchical": False},
    {"temporal_reconstruction": False},
    {"temporal_input": "qz"},
    {"temporal_input": "qa"},
    {"spatial_input": "qz_prime"},
    {"spatial_input": "both"},
    {"n_sub_codes": 32, "n_codes": 8},
    {"lambda_temp": 2.0},
    {"lipschitz_mode": "liu", "omega_depth": 2},
    {"timestamp_mode": "chunk"},
    {"codebook_init": "batch", "dead_code_threshold": 0.0},
]


@pytest.mark.parametrize("kw", ABLATIONS, ids=lambda kw: ",".join(f"{k}={v}" for k, v in kw.items()) or "default")
def test_histat_ablations_forward_backward_decode(kw):
    torch.manual_seed(0)
    cfg = HiSTATConfig(**kw)
    tok = make_tokenizer(cfg)
    x, t = _batch()
    out = tok(x, None if cfg.timestamp_mode == "chunk" else t)
    out.loss.backward()
    assert torch.isfinite(out.loss)
    assert tok.encoder[0].weight.grad.abs().sum() > 0
    assert out.embeddings.shape == (B, S, tok.embedding_dim)
    assert out.codes.shape == (B, S, 2 if cfg.hierarchical else 1) and out.codes.dtype == torch.long
    assert ("temp" in out.losses) == cfg.temporal_reconstruction
    tok.eval()
    with torch.no_grad():
        ref = tok(x, t)
        # decode(codes) rebuilds exactly what the spatial decoder read.
        assert torch.allclose(tok.decode(ref.codes), ref.reconstruction, atol=1e-5)
        # The no-grad encode path (per-sub-code table) gives the same embeddings and codes.
        emb, codes = tok.encode_with_codes(x)
        assert torch.equal(codes, ref.codes)
        assert torch.allclose(emb, ref.embeddings, atol=1e-5)
    assert tok.flops_per_action(training=True) > tok.flops_per_action(training=False) > 0


def test_bad_inputs_raise_clear_errors():
    tok = HiSTATTokenizer(HiSTATConfig())
    x, t = _batch()
    with pytest.raises(TokenizerInputError, match="timestamps"):
        tok(x)  # episode mode needs the caller's timestamps
    with pytest.raises(TokenizerInputError, match="action_dim"):
        tok(torch.randn(B, S, 5), t)
    with pytest.raises(TokenizerInputError, match="action_is_pad"):
        tok(x, t, action_is_pad=torch.zeros(B, S + 1, dtype=torch.bool))
    with pytest.raises(TokenizerInputError, match="codes"):
        tok.decode(torch.zeros(B, S, 1, dtype=torch.long))
    with pytest.raises(TokenizerInputError, match=r"\[0, 16\)"):
        tok.decode(torch.full((B, S, 2), 16, dtype=torch.long))
    with pytest.raises(ValueError, match="spatial_input"):
        HiSTATConfig(spatial_input="qz")


@pytest.mark.parametrize("name", ["histat", "lipvq", "vq", "lfq"])
def test_padded_actions_do_not_enter_the_losses(name):
    torch.manual_seed(0)
    cfg = {"histat": HiSTATConfig, "lipvq": LipVQConfig, "vq": VQConfig, "lfq": LFQConfig}[name]()
    tok = make_tokenizer(cfg).eval()  # eval: no codebook maintenance between the two passes
    x, t = _batch()
    pad = torch.zeros(B, S, dtype=torch.bool)
    pad[:, 10:] = True
    garbage = x.clone()
    garbage[pad] = 50.0
    with torch.no_grad():
        a, b = tok(x, t, action_is_pad=pad), tok(garbage, t, action_is_pad=pad)
        full = tok(garbage, t)
    for k in a.losses:
        assert torch.allclose(a.losses[k], b.losses[k], atol=1e-5), k
    assert not torch.allclose(full.losses["spat"], a.losses["spat"])


def test_state_dict_round_trip_keeps_codes():
    torch.manual_seed(0)
    tok = HiSTATTokenizer(HiSTATConfig(codebook_init="batch"))
    x, t = _batch()
    tok(x, t)  # initialises codebooks and EMA buffers
    fresh = HiSTATTokenizer(HiSTATConfig(codebook_init="batch"))
    fresh.load_state_dict(tok.state_dict())
    tok.eval(), fresh.eval()
    with torch.no_grad():
        assert torch.equal(tok.encode_with_codes(x)[1], fresh.encode_with_codes(x)[1])


# -- codebook health ----------------------------------------------------------------------------------
def test_dead_codes_are_reseeded_from_batch_latents():
    torch.manual_seed(0)
    vq = VectorQuantizer(4, 8, dead_code_threshold=0.05, ema_decay=0.5)
    off = VectorQuantizer(4, 8, dead_code_threshold=0.0, ema_decay=0.5)
    off.load_state_dict(vq.state_dict())
    x = torch.randn(256, 4) + 5.0  # far from the U(-1/8, 1/8) init: one code wins everything at first
    for q in (vq, off):
        for _ in range(10):
            out = q(x)
    assert float(off(x).usage) == pytest.approx(1 / 8)
    assert float(vq(x).usage) > 0.5
    assert float(vq(x).perplexity) > 3


# -- short training runs ------------------------------------------------------------------------------
def multiphase_episodes(n_episodes: int = 48, seed: int = 0, noise: float = 0.02, jitter: float = 0.2):
    """Synthetic demonstrations of one task: reach / grasp / lift / place phases, each a smooth
    velocity bump along the task's phase direction (jittered per episode), gripper open/close,
    plus noise; normalised per dimension. Returns a list of (L, 7) episodes."""
    g = torch.Generator().manual_seed(seed)
    task_dirs = torch.randn(4, 6, generator=g) * torch.tensor([1, 1, 1, 0.3, 0.3, 0.3])
    episodes = []
    for _ in range(n_episodes):
        parts = []
        for phase, length in enumerate(torch.randint(10, 24, (4,), generator=g).tolist()):
            s = torch.linspace(0, 1, length)
            bump = torch.sin(math.pi * s)[:, None]
            direction = task_dirs[phase] + jitter * torch.randn(6, generator=g)
            a = torch.zeros(length, 7)
            a[:, :6] = bump * direction * (0.1 if phase == 1 else 1.0)
            a[:, 6] = [-torch.ones(length), torch.tanh(6 * (s - 0.5)), torch.ones(length),
                       -torch.tanh(6 * (s - 0.7))][phase]
            parts.append(a)
        ep = torch.cat(parts)
        episodes.append(ep + noise * torch.randn(ep.shape, generator=g))
    flat = torch.cat(episodes)
    mean, std = flat.mean(0), flat.std(0)
    return [(e - mean) / std for e in episodes]


def windows(episodes, seq_len: int = S, stride: int = 4):
    xs, ts = [], []
    for e in episodes:
        t = torch.arange(e.shape[0]) / (e.shape[0] - 1)
        for i in range(0, e.shape[0] - seq_len + 1, stride):
            xs.append(e[i:i + seq_len])
            ts.append(t[i:i + seq_len])
    return torch.stack(xs), torch.stack(ts)


def _train(tok, X, T, steps: int, batch: int = 32):
    g = torch.Generator().manual_seed(0)
    opt = torch.optim.Adam(tok.parameters(), lr=1e-3)
    for _ in range(steps):
        idx = torch.randint(0, X.shape[0], (batch,), generator=g)
        out = tok(X[idx], T[idx])
        opt.zero_grad()
        out.loss.backward()
        opt.step()
    tok.eval()
    with torch.no_grad():
        return tok(X, T)


@pytest.fixture(scope="module")
def synthetic():
    return windows(multiphase_episodes())


def test_histat_trains_on_multiphase_trajectories(synthetic):
    X, T = synthetic
    torch.manual_seed(0)
    tok = HiSTATTokenizer(HiSTATConfig(codebook_init="batch"))
    out = _train(tok, X, T, steps=500)
    ratio = out.metrics["recon_mse"] / float(X.var())
    print(f"HiST-AT: recon MSE / variance = {ratio:.3f}, metrics = {out.metrics}")
    # The spatial decoder reads Q^A, one of 16 action prototypes per action, so the error is bounded
    # below by 16-centre k-means on the actions: ~0.13x the variance on this data. Measured after 500
    # steps: 0.199 here; 0.21 / 0.21 with torch seeds 0 / 1 before the fused straight-through op
    # changed float rounding (0.26 / 0.23 after 300 steps), so the bound leaves seed-noise margin.
    assert ratio < 0.25
    assert out.codes[..., 0].unique().numel() >= 8  # of 64 sub-action codes
    assert out.codes[..., 1].unique().numel() >= 4  # of 16 action codes
    assert out.metrics["temp_mse"] < 0.5 * float(T.var())  # beats predicting the mean timestamp


def test_lipvq_trains_on_multiphase_trajectories(synthetic):
    X, T = synthetic
    torch.manual_seed(0)
    tok = LipVQVAETokenizer(LipVQConfig(codebook_init="batch"))
    out = _train(tok, X, T, steps=300)
    ratio = out.metrics["recon_mse"] / float(X.var())
    print(f"LipVQ-VAE: recon MSE / variance = {ratio:.3f}, metrics = {out.metrics}")
    assert ratio < 0.2
    assert out.codes.unique().numel() >= 64


@pytest.mark.parametrize("weighted", [False, True])
def test_fused_commit_codebook_losses_match_the_stop_gradient_formulas(weighted):
    from lerobot_histat.tokenizers.quantize import commit_codebook_losses, quantize_with_losses

    g = torch.Generator().manual_seed(0)
    x = torch.randn(50, 8, dtype=torch.double, generator=g, requires_grad=True)
    q = torch.randn(50, 8, dtype=torch.double, generator=g, requires_grad=True)
    w = torch.rand(50, dtype=torch.double, generator=g) if weighted else None
    w = None if w is None else w / w.sum()
    commit, codebook = commit_codebook_losses(x, q, w)
    ref_c, ref_b = ((x - q.detach()) ** 2).sum(-1), ((x.detach() - q) ** 2).sum(-1)
    ref_c, ref_b = (ref_c.mean(), ref_b.mean()) if w is None else ((ref_c * w).sum(), (ref_b * w).sum())
    assert torch.allclose(commit, ref_c) and torch.allclose(codebook, ref_b)
    quantized, commit, codebook = quantize_with_losses(x, q, w)
    ref_q = x + (q - x).detach()
    assert torch.equal(quantized, q.detach())
    probe = torch.randn(50, 8, dtype=torch.double, generator=g)
    got = torch.autograd.grad((quantized * probe).sum() + 3 * commit + 5 * codebook, [x, q])
    want = torch.autograd.grad((ref_q * probe).sum() + 3 * ref_c + 5 * ref_b, [x, q])
    assert all(torch.allclose(a, b) for a, b in zip(got, want))


# -- loss assembly ------------------------------------------------------------------------------------
# Non-default weights, all different, so a weight applied to the wrong term shows.
WEIGHTED = {
    "histat": (HiSTATConfig(lambda_vq=0.3, lambda_spat=0.7, lambda_temp=0.05, lambda_reg=0.01),
               lambda L: 0.3 * (L["commit_z"] + L["codebook_z"] + L["commit_a"] + L["codebook_a"])
               + 0.7 * L["spat"] + 0.05 * L["temp"] + 0.01 * (L["reg_z"] + L["reg_a"])),
    "lipvq": (LipVQConfig(beta=0.4, lambda_reg=0.01),
              lambda L: L["spat"] + 0.4 * (L["commit"] + L["codebook"]) + 0.01 * L["reg"]),
    "vq": (VQConfig(beta=0.4), lambda L: L["spat"] + 0.4 * (L["commit"] + L["codebook"])),
    "lfq": (LFQConfig(beta=0.4, entropy_weight=0.2, n_bits=6),
            lambda L: L["spat"] + 0.4 * L["commit"] + 0.2 * L["entropy"]),
}


@pytest.mark.parametrize("name", list(WEIGHTED))
def test_loss_is_the_weighted_sum_of_the_named_terms(name):
    cfg, expected = WEIGHTED[name]
    torch.manual_seed(0)
    tok = make_tokenizer(cfg)
    x, t = _batch()
    out = tok(x, t)
    torch.testing.assert_close(out.loss, expected(out.losses), rtol=1e-6, atol=0)


def test_quantizers_own_their_loss_weights():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(64, 6, generator=g)
    vq = VectorQuantizer(6, 8, commit_weight=0.3, codebook_weight=0.7, init="batch")
    out = vq(x)
    assert set(out.losses) == {"commit", "codebook"}
    torch.testing.assert_close(out.loss, 0.3 * out.losses["commit"] + 0.7 * out.losses["codebook"])
    lfq = LookupFreeQuantizer(6, commit_weight=0.3, entropy_weight=0.2)
    out = lfq(x)
    assert set(out.losses) == {"commit", "entropy"}
    torch.testing.assert_close(out.loss, 0.3 * out.losses["commit"] + 0.2 * out.losses["entropy"])
