"""LLaMA-style decoder: KV-cache decoding, causality, padding invariance, length limit."""

import dataclasses

import pytest
import torch

from lerobot_histat.policies.transformer import CausalDecoder, DecoderConfig, SequenceTooLongError


def _model(**kw) -> CausalDecoder:
    torch.manual_seed(0)
    cfg = DecoderConfig(d_model=32, n_layers=2, n_heads=4, dropout=0.0, max_seq_len=64, **kw)
    return CausalDecoder(cfg).eval()


def test_kv_cache_incremental_equals_full_recompute():
    m = _model()
    x = torch.randn(3, 20, 32)
    full = m(x)
    cache = m.new_cache()
    # A prompt chunk of 7 tokens, then one token at a time, then a chunk of 2 (mixed step sizes).
    outs = [m(x[:, :7], cache=cache)]
    for t in range(7, 18):
        outs.append(m(x[:, t : t + 1], cache=cache))
    outs.append(m(x[:, 18:], cache=cache))
    inc = torch.cat(outs, dim=1)
    assert cache.length == 20
    torch.testing.assert_close(inc, full, atol=1e-5, rtol=0)


def test_causal_future_tokens_do_not_change_past_outputs():
    m = _model()
    x = torch.randn(2, 12, 32)
    y = x.clone()
    y[:, 8:] = torch.randn(2, 4, 32)
    torch.testing.assert_close(m(x)[:, :8], m(y)[:, :8], atol=1e-5, rtol=0)
    assert not torch.allclose(m(x)[:, 8:], m(y)[:, 8:], atol=1e-3)


def test_padding_in_the_middle_matches_unpadded_sequence():
    """Rotary positions are relative: masked pads + explicit position ids reproduce the unpadded output."""
    m = _model()
    a, b = torch.randn(1, 5, 32), torch.randn(1, 6, 32)
    ref = m(torch.cat([a, b], 1))
    pad = torch.randn(1, 3, 32) * 100  # garbage that must not leak in
    x = torch.cat([a, pad, b], 1)
    valid = torch.ones(1, 14, dtype=torch.bool)
    valid[:, 5:8] = False
    pos = torch.cat([torch.arange(5), torch.zeros(3, dtype=torch.long), torch.arange(5, 11)])[None]
    out = m(x, positions=pos, valid=valid)
    torch.testing.assert_close(out[valid][None], ref, atol=1e-5, rtol=0)


def test_sequence_longer_than_max_seq_len_is_refused():
    m = _model()
    with pytest.raises(SequenceTooLongError, match="max_seq_len=64"):
        m(torch.randn(1, 65, 32))
    cache = m.new_cache()
    m(torch.randn(1, 64, 32), cache=cache)
    with pytest.raises(SequenceTooLongError):
        m(torch.randn(1, 1, 32), cache=cache)


def test_config_errors_and_paper_scale_reachable():
    with pytest.raises(ValueError, match="divisible"):
        DecoderConfig(d_model=30, n_heads=4)
    cfg = DecoderConfig(d_model=768, n_layers=12, n_heads=12)
    assert cfg.ffn_hidden == 2048
    # Build one block of the paper-scale width (12 of them would only cost test time).
    m = CausalDecoder(dataclasses.replace(cfg, n_layers=1))
    per_block = sum(p.numel() for p in m.blocks[0].parameters())
    assert per_block == 4 * 768**2 + 3 * 768 * 2048 + 2 * 768
    assert m.blocks[0].attn.n_heads == 12 and m.rope_cos.shape == (cfg.max_seq_len, 32)
