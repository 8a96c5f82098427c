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


def test_shared_prefix_cache_gather_equals_separate_sequences():
    """A prompt encoded once and gathered into several rows == each row's full sequence (the training path
    that shares one prompt across query windows), with padded prompts and padded queries."""
    m = _model()
    prompts, queries = torch.randn(2, 6, 32), torch.randn(3, 5, 32)
    p_valid = torch.ones(2, 6, dtype=torch.bool)
    p_valid[1, 4:] = False  # prompt 1 is shorter
    q_valid = torch.ones(3, 5, dtype=torch.bool)
    q_valid[2, :2] = False  # query 2 starts with pads (a window at an episode start)
    index = torch.tensor([1, 0, 1])
    cache = m.new_cache()
    m(prompts, (p_valid.long().cumsum(1) - 1).clamp(min=0), p_valid, cache=cache)
    start = p_valid.long().sum(1)[index]
    out = m(queries, (q_valid.long().cumsum(1) - 1).clamp(min=0) + start[:, None], q_valid,
            cache=cache.gather(index))
    for b in range(3):
        seq = torch.cat([prompts[index[b]][p_valid[index[b]]], queries[b][q_valid[b]]])[None]
        ref = m(seq)[0, -int(q_valid[b].sum()):]
        torch.testing.assert_close(out[b][q_valid[b]], ref, atol=1e-5, rtol=0)


def test_fused_attention_paths_equal_the_masked_path():
    """No pads and no cache -> is_causal; one new token after a full cache -> no mask: same numbers as an
    explicit boolean mask."""
    m = _model()
    x = torch.randn(2, 9, 32)
    valid = torch.ones(2, 9, dtype=torch.bool)
    mask, causal = CausalDecoder._attention_mask(valid, None, 2, 9, x.device)
    assert mask is None and causal
    full = m(x)
    valid_pad = valid.clone()
    valid_pad[:, 0] = False  # forces the boolean mask; token 0 hidden from everyone else
    explicit = m(torch.cat([torch.zeros(2, 1, 32), x], 1),
                 torch.cat([torch.zeros(2, 1, dtype=torch.long), torch.arange(9).expand(2, 9)], 1),
                 torch.cat([torch.zeros(2, 1, dtype=torch.bool), valid], 1))[:, 1:]
    torch.testing.assert_close(explicit, full, atol=1e-5, rtol=0)
    cache = m.new_cache()
    m(x[:, :8], cache=cache)
    mask, causal = CausalDecoder._attention_mask(torch.ones(2, 1, dtype=torch.bool), cache, 2, 1, x.device)
    assert mask is None and not causal


def test_rollout_context_window_equals_a_fresh_window():
    """After the window slides, the newest output equals a full pass over prompt + the kept steps."""
    from lerobot_histat.policies.transformer import RolloutContext

    m = _model()
    prompt, steps = torch.randn(1, 6, 32), torch.randn(1, 20, 32)  # steps: o1, a1, o2, a2, ...
    ctx = RolloutContext(m, window_steps=4)
    ctx.start(prompt, torch.ones(1, 6, dtype=torch.bool))
    out = ctx.append(steps[:, :1])
    seen = [1]
    for t in range(1, 10):
        out = ctx.append(steps[:, 2 * t - 1: 2 * t + 1])  # [a_t, o_t+1]
        seen.append(ctx.steps)
        kept = steps[:, 2 * t + 1 - (2 * ctx.steps - 1): 2 * t + 1]
        ref = m(torch.cat([prompt, kept], 1))[:, -1]
        torch.testing.assert_close(out[:, -1], ref, atol=1e-5, rtol=0)
        assert ctx.query.shape[1] == 2 * ctx.steps - 1 <= 7
    assert seen == [1, 2, 3, 4, 3, 4, 3, 4, 3, 4]  # drops the older half (2 steps) when full
    # window_steps=1: no history at all, only the newest observation after the prompt.
    ctx = RolloutContext(m, window_steps=1)
    ctx.start(prompt, torch.ones(1, 6, dtype=torch.bool))
    ctx.append(steps[:, :1])
    out = ctx.append(steps[:, 1:3])
    assert ctx.steps == 1
    torch.testing.assert_close(out[:, -1], m(torch.cat([prompt, steps[:, 2:3]], 1))[:, -1], atol=1e-5, rtol=0)
