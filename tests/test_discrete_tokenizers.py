"""Quantisation bounds and failure behaviour of the binning and FAST tokenizers, and the MLP's
detached decoder.

Bounds used (derived, not measured):
- binning: a value inside the fitted range is reconstructed at its bin centre, so the error is at
  most half a bin width, ``(max - min) / (2 n_bins)``, per dimension;
- FAST: rounding ``scale * c_k`` moves each DCT coefficient by at most ``0.5 / scale``, so the
  coefficient error vector of one dimension has L2 norm <= ``sqrt(S) * 0.5 / scale``; the orthonormal
  inverse DCT preserves L2 norms, so the chunk error along time (and hence every single element) is
  bounded by the same number in the normalised [-1, 1] space, times ``(q_high - q_low) / 2`` after
  un-normalising. It holds for chunks whose coefficients lie in the fitted alphabet, which includes
  every chunk inside the fitted quantile range. Values outside that range are not clipped (as FAST's
  reference processor); ``test_fast_round_trip_matches_reference_with_out_of_range_values``.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
import scipy.fft
import torch
from lerobot_histat.datasets.synthetic import smooth_trajectories

from lerobot_histat.tokenizers import TokenizerInputError
from lerobot_histat.tokenizers.binning import BinningConfig, BinningTokenizer
from lerobot_histat.tokenizers.fast import FASTConfig, FASTTokenizer
from lerobot_histat.tokenizers.mlp import MLPConfig, MLPTokenizer

D, S = 7, 16


def smooth_episodes(n_ep: int, length: int, seed: int = 0) -> torch.Tensor:
    """Smooth 7-d trajectories ``(n_ep, length, D)``: two slow sines per dimension."""
    return smooth_trajectories(n_ep, length, D, seed=seed)


@pytest.fixture(scope="module")
def train_episodes():
    return smooth_episodes(80, 80, seed=1)


@pytest.fixture(scope="module")
def fast(train_episodes):
    tok = FASTTokenizer(FASTConfig(action_dim=D, seq_len=S))
    tok.fit(train_episodes.reshape(-1, D), torch.arange(80).repeat_interleave(80))
    return tok.eval()


def in_fast_range(tok: FASTTokenizer, x: torch.Tensor) -> torch.Tensor:
    return torch.minimum(torch.maximum(x, tok.q_low), tok.q_high)


# -- binning ----------------------------------------------------------------------------------------
def test_binning_round_trip_within_half_bin(train_episodes):
    tok = BinningTokenizer(BinningConfig(action_dim=D))
    tok.fit(train_episodes.reshape(-1, D))
    x = torch.minimum(torch.maximum(smooth_episodes(32, S, seed=7), tok.action_min), tok.action_max)
    out = tok(x)
    assert out.codes.shape == (32, S, D) and out.codes.dtype == torch.long
    assert out.codes.min() >= 0 and out.codes.max() <= 255
    half = tok.bin_width / 2
    err = (out.reconstruction - x).abs().amax(dim=(0, 1))
    assert (err <= half + 1e-6).all(), f"max error {err} exceeds half bin width {half}"
    assert err.max() > half.max() / 10  # it is a real quantiser, not an identity
    torch.testing.assert_close(tok.decode(out.codes), out.reconstruction)
    # Bin width comes from the fitted range: 256 bins between min and max of each dimension.
    flat = train_episodes.reshape(-1, D)
    torch.testing.assert_close(tok.bin_width, (flat.max(0).values - flat.min(0).values) / 256)


def test_binning_clamps_out_of_range_and_handles_constant_dims():
    data = torch.randn(500, D)
    data[:, 2] = 0.3  # a constant dimension must not divide by zero
    tok = BinningTokenizer(BinningConfig(action_dim=D))
    tok.fit(data)
    x = torch.full((1, 2, D), 100.0)
    x[0, 1] = -100.0
    codes = tok(x).codes
    assert codes[0, 0].tolist() == [255] * D and codes[0, 1].tolist() == [0] * D
    rec = tok(torch.full((1, 1, D), 0.3)).reconstruction
    assert abs(float(rec[0, 0, 2]) - 0.3) < 1e-5 and torch.isfinite(rec).all()


def test_binning_fit_rejects_bad_data():
    tok = BinningTokenizer(BinningConfig(action_dim=D))
    with pytest.raises(TokenizerInputError, match="shape"):
        tok.fit(torch.zeros(10, D + 1))
    bad = torch.zeros(10, D)
    bad[3, 1] = float("nan")
    with pytest.raises(TokenizerInputError, match="NaN"):
        tok.fit(bad)
    assert not tok.is_fitted  # a failed fit leaves the tokenizer unfitted


# -- FAST -----------------------------------------------------------------------------------------
def test_fast_coefficients_match_scipy_dct_low_frequencies_first(fast):
    x = in_fast_range(fast, smooth_episodes(3, S, seed=9))
    q = fast.coefficients(x)[:, 0]  # chunk starting at position 0 = the whole sequence
    norm = (2 * (x - fast.q_low) / (fast.q_high - fast.q_low) - 1).numpy()
    ref = np.round(scipy.fft.dct(norm, axis=1, norm="ortho") * 10.0)
    np.testing.assert_array_equal(q.numpy(), ref)
    # The BPE input string lists the k=0 coefficient of every dimension first, then k=1, ...
    chars = fast._to_strings(q.reshape(3, -1).numpy())[0]
    assert chars[:D] == "".join(fast.coefficient_char(int(v)) for v in ref[0, 0])
    assert chars[D:2 * D] == "".join(fast.coefficient_char(int(v)) for v in ref[0, 1])


def _reference_fast_round_trip(windows: np.ndarray, q_low: np.ndarray, q_high: np.ndarray,
                               scale: float) -> np.ndarray:
    """FAST's reference quantisation of chunks ``(..., S, D)``: quantile-normalise (no clipping),
    orthonormal DCT-II along time, x scale, round, then the inverse of each step."""
    norm = 2 * (windows - q_low) / (q_high - q_low) - 1
    q = np.round(scipy.fft.dct(norm, axis=-2, norm="ortho") * scale)
    return (scipy.fft.idct(q / scale, axis=-2, norm="ortho") + 1) / 2 * (q_high - q_low) + q_low


def test_fast_round_trip_matches_reference_with_out_of_range_values(fast):
    """Held-out smooth trajectories have ~2.5% of their normalised values outside [-1, 1] (the 1st/99th
    percentile range). FAST's round-trip error over all their chunks must be no worse than the reference
    algorithm's. Before this test, FAST clipped normalised values to [-1, 1]: its MSE here was 5.05e-4
    against the reference's 1.98e-4 (2.5x), all of it from chunks with clipped values."""
    x = smooth_episodes(40, 80, seed=41)
    n = x.shape[1] - S + 1  # chunks that fit inside the sequence
    windows = np.stack([x.numpy()[:, i:i + S] for i in range(n)], axis=1)  # (B, n, S, D)
    lo, hi, scale = fast.q_low.numpy(), fast.q_high.numpy(), fast.config.scale
    norm = 2 * (windows - lo) / (hi - lo) - 1
    assert (np.abs(norm) > 1).mean() > 0.01  # the data does exercise out-of-range values
    with torch.no_grad():
        codes = fast(x).codes[:, :n]
        ours = fast.decode_chunks(codes.reshape(-1, codes.shape[-1])).reshape(windows.shape).numpy()
    mse_ours = float(((ours - windows) ** 2).mean())
    mse_ref = float(((_reference_fast_round_trip(windows, lo, hi, scale) - windows) ** 2).mean())
    assert mse_ours <= mse_ref * (1 + 1e-4), (mse_ours, mse_ref)
    # Clipping (the old behaviour) is measurably worse on this data, so the test can tell them apart.
    clipped = (np.clip(norm, -1, 1) + 1) / 2 * (hi - lo) + lo
    mse_clipped = float(((_reference_fast_round_trip(clipped, lo, hi, scale) - windows) ** 2).mean())
    assert mse_clipped > 2 * mse_ref, (mse_clipped, mse_ref)


def test_fast_round_trip_within_rounding_bound(fast):
    x = in_fast_range(fast, smooth_episodes(64, S, seed=11))
    c = fast.config
    bound = math.sqrt(S) * 0.5 / c.scale * (fast.q_high - fast.q_low) / 2  # per dimension
    out = fast(x)
    # Per-action reconstruction (first element of each position's chunk).
    err = (out.reconstruction - x).abs().amax(dim=(0, 1))
    assert (err <= bound + 1e-5).all(), f"max error {err} above bound {bound}"
    # Whole chunk starting at position 0: the L2 error along time per dimension obeys the same bound.
    chunk = fast.decode_chunks(out.codes[:, 0])
    l2 = (chunk - x).norm(dim=1)  # (N, D)
    assert (l2 <= bound + 1e-5).all(), f"chunk L2 error {l2.max(0).values} above bound {bound}"
    assert l2.max() > 0  # rounding does lose information
    torch.testing.assert_close(fast.decode(out.codes), out.reconstruction, atol=1e-5, rtol=0)


def test_fast_vocabulary_is_learned_and_compresses(fast, train_episodes):
    vocab = fast.bpe.get_vocab()
    n_merges = len(vocab) - fast.alphabet_size
    assert n_merges > 100, f"only {n_merges} merges learned"
    assert max(len(tok) for tok in vocab) > 1
    # Every coefficient of the alphabet is a token, so no (clamped) input can hit an unknown character;
    # the alphabet covers at least every chunk inside the quantile range.
    low, high = fast.coeff_range.tolist()
    assert low <= -fast.config.coeff_max and high >= fast.config.coeff_max
    assert all(fast.coefficient_char(v) in vocab for v in range(low, high + 1))
    out = fast(smooth_episodes(64, 2 * S, seed=13))
    assert out.metrics["compression_ratio"] > 1.5, out.metrics
    assert (out.codes >= 0).sum(-1).max() <= fast.max_tokens


def test_fast_encodes_unseen_extreme_chunks(fast):
    """A chunk unlike the training data (alternating +-max) still encodes and decodes validly."""
    x = torch.where(torch.arange(S)[:, None] % 2 == 0, fast.q_high, fast.q_low).expand(2, S, D).contiguous()
    out = fast(x)
    chunk = fast.decode_chunks(out.codes[:, 0])
    bound = math.sqrt(S) * 0.5 / fast.config.scale * (fast.q_high - fast.q_low) / 2
    assert ((chunk - x).norm(dim=1) <= bound + 1e-5).all()


def test_fast_invalid_tokens_decode_to_zeros(fast, caplog):
    x = smooth_episodes(3, S, seed=17)
    codes = fast(x).codes[:, :1].clone()  # (3, 1, T)
    n0 = int((codes[1, 0] >= 0).sum())
    codes[1, 0, 0] = fast.config.vocab_size + 5  # unknown id
    n2 = int((codes[2, 0] >= 0).sum())
    codes[2, 0, n2 - 1] = -1  # drop a token: wrong number of coefficients
    assert n0 >= 1
    with caplog.at_level(logging.WARNING, logger="lerobot_histat.tokenizers.fast"):
        rec = fast.decode(codes)
    assert torch.equal(rec[1:], torch.zeros_like(rec[1:]))
    assert rec[0].abs().sum() > 0  # the valid row still decodes
    messages = " ".join(r.getMessage() for r in caplog.records)
    assert "outside the vocabulary" in messages and "coefficients, expected" in messages


def test_fast_state_loads_json_of_another_length(fast, train_episodes):
    other = FASTTokenizer(FASTConfig(action_dim=D, seq_len=S, vocab_size=300))
    other.fit(train_episodes[:10].reshape(-1, D) * 0.5)
    state = fast.state_dict()
    assert state["bpe_json"].dtype == torch.uint8 and state["bpe_json"].numel() != other.bpe_json.numel()
    other_big = FASTTokenizer(FASTConfig(action_dim=D, seq_len=S))
    other_big.fit(train_episodes[:10].reshape(-1, D) * 0.5)
    other_big.load_state_dict(state)
    x = smooth_episodes(4, S, seed=19)
    assert torch.equal(other_big(x).codes, fast(x).codes)
    # A vocabulary larger than the config allows is refused with a clear message.
    with pytest.raises(RuntimeError, match="vocab_size"):
        other.load_state_dict(state)


def test_fast_before_fit_and_bad_fit_input():
    tok = FASTTokenizer(FASTConfig(action_dim=D, seq_len=S))
    assert tok.min_seq_len == S
    with pytest.raises(TokenizerInputError, match="before fitting"):
        tok(torch.zeros(1, S, D))
    with pytest.raises(TokenizerInputError, match="before fitting"):
        tok.decode(torch.zeros(1, S, 4, dtype=torch.long))
    with pytest.raises(TokenizerInputError, match="episode_index"):
        tok.fit(torch.zeros(50, D), torch.zeros(49))
    with pytest.raises(ValueError, match="vocab_size"):
        FASTConfig(vocab_size=50)  # below the 81 possible rounded coefficients at S=16, scale=10


def test_fast_fit_keeps_chunks_inside_episodes():
    """Two constant episodes at -1 and +1: chunks crossing the boundary would hold a step, whose DCT
    has non-zero high frequencies; chunks kept inside episodes have only a DC coefficient."""
    a = torch.cat([torch.full((40, D), -1.0), torch.full((40, D), 1.0)])
    tok = FASTTokenizer(FASTConfig(action_dim=D, seq_len=S, low_quantile=0.0, high_quantile=1.0))
    tok.fit(a, torch.arange(2).repeat_interleave(40))
    vocab = tok.bpe.get_vocab()
    dc = round(10 * math.sqrt(S))  # DCT-II (ortho) of a constant +-1 chunk: DC = +-sqrt(S), x scale 10
    merged = [t for t in vocab if len(t) > 1]
    # Every learned merge is built from chunk strings [DC, 0, 0, ...]: only DC = +-40 and zeros.
    allowed = {tok.coefficient_char(v) for v in (0, dc, -dc)}
    assert merged and all(set(t) <= allowed for t in merged)


# -- MLP ------------------------------------------------------------------------------------------
def test_mlp_decoder_is_trained_on_detached_embeddings():
    torch.manual_seed(0)
    tok = MLPTokenizer(MLPConfig(action_dim=D))
    x = smooth_episodes(4, S, seed=23)
    out = tok(x)
    assert out.codes is None
    out.loss.backward()
    assert all(p.grad is None for p in tok.encoder.parameters())  # the encoder is not shaped by it
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in tok.decoder.parameters())
    opt = torch.optim.Adam(tok.decoder.parameters(), lr=1e-2)
    first = float(out.losses["reconstruction"].detach())
    for _ in range(40):
        opt.zero_grad()
        loss = tok(x).loss
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.3 * first, (first, float(loss.detach()))


def test_mlp_flops_match_flop_counter():
    from torch.utils.flop_counter import FlopCounterMode

    tok = MLPTokenizer(MLPConfig(action_dim=D))
    x = smooth_episodes(8, S, seed=29)
    with FlopCounterMode(display=False) as enc_counter, torch.no_grad():
        tok.encode(x)
    assert enc_counter.get_total_flops() == tok.flops_per_action(False) * 8 * S
    with FlopCounterMode(display=False) as train_counter:
        tok(x).loss.backward()
    assert train_counter.get_total_flops() == tok.flops_per_action(True) * 8 * S


def test_fast_failed_fit_keeps_previous_state(fast, train_episodes, monkeypatch):
    import copy

    import lerobot_histat.tokenizers.fast as fast_module

    tok = copy.deepcopy(fast)
    before = {k: v.clone() for k, v in tok.state_dict().items()}

    def broken_trainer(*args, **kwargs):
        raise RuntimeError("simulated BPE trainer failure")

    monkeypatch.setattr(fast_module.trainers, "BpeTrainer", broken_trainer)
    with pytest.raises(RuntimeError, match="simulated"):
        tok.fit(train_episodes.reshape(-1, D) * 3.0)  # different data: quantiles would change
    after = tok.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    x = smooth_episodes(2, S, seed=31)
    assert torch.equal(tok(x).codes, fast(x).codes)


def test_fast_alphabet_is_fitted_and_old_states_still_load():
    # All training values inside the quantile range: the alphabet is the in-range bound [-40, 40].
    a = smooth_episodes(10, 40, seed=3).reshape(-1, D)
    cfg = FASTConfig(action_dim=D, seq_len=S, low_quantile=0.0, high_quantile=1.0)
    tok = FASTTokenizer(cfg)
    tok.fit(a)
    assert tok.coeff_range.tolist() == [-cfg.coeff_max, cfg.coeff_max]
    # A state saved before the alphabet was a buffer (no `coeff_range`) loads strictly, same codes.
    old_state = {k: v for k, v in tok.state_dict().items() if k != "coeff_range"}
    fresh = FASTTokenizer(cfg)
    fresh.load_state_dict(old_state)
    x = smooth_episodes(3, S, seed=5)
    assert torch.equal(fresh(x).codes, tok(x).codes)
    # Outliers far beyond the 1st-99th percentiles widen the alphabet past a small vocabulary: refused.
    spiky = torch.randn(2000, D, generator=torch.Generator().manual_seed(0))
    spiky[::40] *= 30
    small = FASTTokenizer(FASTConfig(action_dim=D, seq_len=S, vocab_size=100))
    with pytest.raises(TokenizerInputError, match="vocab_size=100"):
        small.fit(spiky)
    assert not small.is_fitted
