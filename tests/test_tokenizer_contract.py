"""The contract every action tokenizer keeps, checked for all seven registered names.

Each test is parametrised over the seven tokenizer names of the paper; every name must be registered
(a package that does not import fails here, it is not skipped).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field

import draccus
import pytest
import torch
from safetensors.torch import load_file, save_file
from lerobot_histat.datasets.synthetic import smooth_trajectories
from torch.utils.flop_counter import FlopCounterMode

import lerobot_histat.tokenizers as T

NAMES = ["histat", "lipvq", "vq", "lfq", "fast", "bin", "mlp"]
# Tokenizers whose own loss trains parameters (bin and FAST only have embedding tables that the
# policy's loss trains; their own loss is a 0-tensor with a graph path).
SELF_SUPERVISED = {"histat", "lipvq", "vq", "lfq", "mlp"}
# Tokenizers that read whole chunks and so have a chunk length `seq_len` (= their min_seq_len); all
# others encode each action on its own and take whatever length the policy hands over.
CHUNKED = {"fast"}
B, S, D = 4, 16, 7


def config_class(name: str):
    if name not in T.REGISTRY:
        pytest.fail(f"tokenizer {name!r} is not registered; REGISTRY has {sorted(T.REGISTRY)}")
    return T.TokenizerConfig.get_choice_class(name)


def make_config(name: str, **kw):
    """Config for ``name`` with action_dim D (and chunk length S where the tokenizer has one)."""
    if name in CHUNKED:
        kw.setdefault("seq_len", S)
    return config_class(name)(action_dim=D, **kw)


def smooth_actions(n_seq: int, length: int, seed: int = 0) -> torch.Tensor:
    """Smooth, bounded 7-d trajectories ``(n_seq, length, D)`` (one slow sine per dimension)."""
    return smooth_trajectories(n_seq, length, D, seed=seed, n_sines=1, amplitude=(0.2, 1.0))


def timestamps_for(actions: torch.Tensor) -> torch.Tensor:
    return torch.linspace(0, 1, actions.shape[1]).expand(actions.shape[0], -1).contiguous()


_FITTED: dict[str, dict[str, torch.Tensor]] = {}


def build(name: str, fit: bool = True):
    """A fresh tokenizer (seeded init); fitted ones are fitted once per session and the fitted
    state is loaded into later instances (fitting FAST's BPE is the slow part)."""
    torch.manual_seed(0)
    tok = T.make_tokenizer(make_config(name))
    if fit and tok.requires_fit:
        if name not in _FITTED:
            episodes = smooth_actions(40, 60, seed=1)
            tok.fit(episodes.reshape(-1, D), torch.arange(40).repeat_interleave(60))
            _FITTED[name] = {k: v.clone() for k, v in tok.state_dict().items()}
        tok.load_state_dict(_FITTED[name])
    return tok


@pytest.fixture(scope="module")
def batch():
    acts = smooth_actions(B, S, seed=2)
    return acts, timestamps_for(acts)


@pytest.mark.parametrize("name", NAMES)
def test_registered_under_its_name(name):
    cls = config_class(name)
    assert cls().type == name
    assert T.REGISTRY[name].config_class is cls


@pytest.mark.parametrize("name", NAMES)
def test_forward_shapes_dtypes_and_losses(name, batch):
    acts, ts = batch
    tok = build(name)
    pad = torch.zeros(B, S, dtype=torch.bool)
    pad[:, -3:] = True
    out = tok(acts, ts, action_is_pad=pad)
    assert out.embeddings.shape == (B, S, tok.embedding_dim) and out.embeddings.dtype == torch.float32
    assert out.reconstruction.shape == (B, S, D) and out.reconstruction.dtype == torch.float32
    if name == "mlp":
        assert out.codes is None
    else:
        assert out.codes is not None and out.codes.dtype == torch.long
        assert out.codes.shape[:2] == (B, S) and out.codes.ndim == 3
    assert out.loss.ndim == 0 and torch.isfinite(out.loss)
    for key, value in out.losses.items():
        assert value.ndim == 0 and torch.isfinite(value), key
    for key, value in out.metrics.items():
        assert isinstance(value, float) and math.isfinite(value), key
    assert torch.isfinite(out.embeddings).all() and torch.isfinite(out.reconstruction).all()

    out.loss.backward()
    grads = [p.grad for p in tok.parameters() if p.requires_grad and p.grad is not None]
    if name in SELF_SUPERVISED:
        assert out.losses, "a learned tokenizer must name its loss terms"
        assert any(g.abs().sum() > 0 for g in grads), "the tokenizer's loss trains none of its parameters"
    else:
        assert float(out.loss.detach()) == 0.0
    # The policy trains through the embeddings: a gradient must reach the tokenizer's parameters.
    tok.zero_grad()
    tok(acts, ts).embeddings.square().sum().backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in tok.parameters())


@pytest.mark.parametrize("name", NAMES)
def test_padding_is_excluded_from_losses(name, batch):
    """Changing padded actions must not change the losses."""
    acts, ts = batch
    tok = build(name).eval()
    pad = torch.zeros(B, S, dtype=torch.bool)
    pad[:, -4:] = True
    noisy = acts.clone()
    noisy[:, -4:] = noisy[:, -4:] + 0.5 * torch.randn(B, 4, D, generator=torch.Generator().manual_seed(3))
    a = tok(acts, ts, action_is_pad=pad)
    b = tok(noisy, ts, action_is_pad=pad)
    if name not in SELF_SUPERVISED:
        # bin and FAST have no self-supervised losses for padding to leak into (FAST's chunk at a valid
        # position legitimately reads later, padded, actions; only the policy's loss trains it).
        assert a.losses == {} and float(a.loss.detach()) == 0.0 and float(b.loss.detach()) == 0.0
        return
    assert a.losses, f"{name} has no named losses to check"
    for key in a.losses:
        assert torch.allclose(a.losses[key], b.losses[key], atol=1e-6), key


@pytest.mark.parametrize("name", NAMES)
def test_decode_matches_forward(name, batch):
    acts, ts = batch
    tok = build(name).eval()
    with torch.no_grad():
        out = tok(acts, ts)
        decoded = tok.decode(out.embeddings if out.codes is None else out.codes)
    assert decoded.shape == (B, S, D)
    torch.testing.assert_close(decoded, out.reconstruction, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("name", NAMES)
def test_safetensors_round_trip(name, batch, tmp_path):
    acts, ts = batch
    tok = build(name)
    # One training pass first, so running statistics (EMA codebooks, ...) are not at their init.
    tok(acts, ts).loss.backward()
    tok.eval()
    path = tmp_path / f"{name}.safetensors"
    save_file({k: v.contiguous() for k, v in tok.state_dict().items()}, str(path))

    torch.manual_seed(123)  # a different init, so equality can only come from the loaded weights
    fresh = T.make_tokenizer(make_config(name)).eval()
    if tok.requires_fit:
        assert not fresh.is_fitted
    fresh.load_state_dict(load_file(str(path)), strict=True)
    assert fresh.is_fitted
    with torch.no_grad():
        a, b = tok(acts, ts), fresh(acts, ts)
    torch.testing.assert_close(b.embeddings, a.embeddings, atol=0, rtol=0)
    torch.testing.assert_close(b.reconstruction, a.reconstruction, atol=0, rtol=0)
    if a.codes is not None:
        assert torch.equal(a.codes, b.codes)


@pytest.mark.parametrize("name", NAMES)
def test_draccus_choice_and_json_round_trip(name, tmp_path):
    config_class(name)
    default = T.TokenizerConfig.get_choice_class("histat")

    @dataclass
    class Holder:
        tokenizer: T.TokenizerConfig = field(default_factory=default)

    cfg = draccus.parse(Holder, args=[f"--tokenizer.type={name}", "--tokenizer.action_dim=5"])
    assert type(cfg.tokenizer) is T.REGISTRY[name].config_class and cfg.tokenizer.action_dim == 5
    # The policy config is saved as JSON by LeRobot (draccus.dump) and read back with draccus.parse.
    encoded = json.loads(json.dumps(draccus.encode(cfg)))
    assert encoded["tokenizer"]["type"] == name
    assert draccus.decode(Holder, encoded) == cfg
    path = tmp_path / "config.json"
    with open(path, "w") as f, draccus.config_type("json"):
        draccus.dump(cfg, f, indent=2)
    with draccus.config_type("json"):
        assert draccus.parse(Holder, config_path=str(path), args=[]) == cfg


@pytest.mark.parametrize("name", NAMES)
def test_seq_len_is_an_option_only_of_chunk_tokenizers(name):
    """The paper's S is the length of the chunks the policy hands over (--policy.chunk_size); only a
    tokenizer that reads whole chunks (FAST) has a seq_len, and there it is its min_seq_len."""
    cls = config_class(name)
    has = "seq_len" in {f.name for f in dataclasses.fields(cls)}
    assert has == (name in CHUNKED)
    default = T.TokenizerConfig.get_choice_class("histat")

    @dataclass
    class Holder:
        tokenizer: T.TokenizerConfig = field(default_factory=default)

    args = [f"--tokenizer.type={name}", "--tokenizer.seq_len=30"]
    if name in CHUNKED:
        cfg = draccus.parse(Holder, args=args)
        assert cfg.tokenizer.seq_len == 30 and cfg.tokenizer.min_seq_len == 30
    else:
        # Refused with "unrecognized arguments" (argparse exits) or "fields `seq_len` are not valid".
        with pytest.raises((SystemExit, draccus.utils.DecodingError)):
            draccus.parse(Holder, args=args)
        with pytest.raises(TypeError, match="seq_len"):
            cls(seq_len=30)
        assert cls().min_seq_len == 1


def test_fast_seq_len_is_its_chunk_length():
    cfg = make_config("fast", seq_len=30)
    tok = T.make_tokenizer(cfg)
    assert tok.min_seq_len == cfg.min_seq_len == 30
    episodes = smooth_actions(20, 60, seed=1)
    tok.fit(episodes.reshape(-1, D), torch.arange(20).repeat_interleave(60))
    acts = smooth_actions(2, 30, seed=4)
    out = tok(acts, timestamps_for(acts))
    assert out.codes.shape == (2, 30, 30 * D)  # one chunk of 30 actions per position
    assert tok.decode_chunks(out.codes[:, 0]).shape == (2, 30, D)
    with pytest.raises(T.TokenizerInputError, match="shorter than the 30 actions"):
        tok(acts[:, :29], timestamps_for(acts[:, :29]))


def test_draccus_selects_fast_with_vocab_size():
    config_class("fast")

    @dataclass
    class Holder:
        tokenizer: T.TokenizerConfig = field(default_factory=T.TokenizerConfig.get_choice_class("histat"))

    cfg = draccus.parse(Holder, args=["--tokenizer.type=fast", "--tokenizer.vocab_size=256"])
    assert type(cfg.tokenizer).__name__ == "FASTConfig" and cfg.tokenizer.vocab_size == 256
    assert T.make_tokenizer(cfg.tokenizer).token_embedding.num_embeddings == 256 + 1


@pytest.mark.parametrize("name", NAMES)
def test_bad_input_raises_clear_errors(name, batch):
    acts, ts = batch
    tok = build(name)
    err = T.TokenizerInputError
    with pytest.raises(err, match="action dimension is 6"):
        tok(acts[..., :6], ts)
    for bad in (float("nan"), float("inf"), -float("inf")):
        broken = acts.clone()
        broken[1, 2, 3] = bad
        with pytest.raises(err, match="NaN or inf"):
            tok(broken, ts)
    short = tok.min_seq_len - 1
    with pytest.raises(err, match="shorter than"):
        tok(acts[:, :short], ts[:, :short])
    with pytest.raises(err, match="shape"):
        tok(acts[0], ts[0])  # no batch dimension
    if tok.requires_fit:
        with pytest.raises(err, match="before fitting"):
            build(name, fit=False)(acts, ts)


@pytest.mark.parametrize("name", NAMES)
def test_flops_per_action_covers_executed_matmuls(name):
    """``flops_per_action`` must count at least the per-action matrix-multiply FLOPs torch actually
    runs (so the benchmark's floor is not flattered), and training must cost more than encoding.

    Encoding may also do per-batch work (HiST-AT evaluates its hierarchy once per sub-code), which
    a per-action count leaves out by design; two batch sizes separate the two: FLOPs(N) = a N + c.
    """
    tok = build(name).eval()
    enc, train = tok.flops_per_action(False), tok.flops_per_action(True)
    assert isinstance(enc, int) and isinstance(train, int) and 0 < enc < train
    counted = {}
    for n_seq in (4, 12):
        acts = smooth_actions(n_seq, S, seed=5)
        with FlopCounterMode(display=False) as counter, torch.no_grad():
            tok.encode(acts, timestamps_for(acts))
        counted[n_seq * S] = counter.get_total_flops()
    (n1, f1), (n2, f2) = sorted(counted.items())
    per_action = (f2 - f1) / (n2 - n1)
    assert per_action <= enc * 1.001, (
        f"encode runs {per_action:.0f} matmul FLOPs per action, flops_per_action(False) says {enc}")
