"""FAST action tokenizer (Pertsch et al. 2025): DCT of action chunks + byte-pair encoding.

Per action chunk of ``seq_len`` actions (``seq_len`` is the DCT chunk length, FAST's time horizon, and
the one tokenizer setting that is a sequence length: see :mod:`~lerobot_histat.tokenizers.base`):

1. normalise each dimension so that its 1st/99th percentiles, fitted on the training actions, map to
   -1 / +1. Values beyond are *not* clipped: FAST normalises with quantiles and its processor
   (``physical-intelligence/fast``, ``processing_action_tokenizer.py``) transforms whatever it is
   given; clipping the ~2% of values outside the range would raise the round-trip error of smooth
   trajectories (``tests/test_discrete_tokenizers.py``; docs/tokenizers.md);
2. DCT-II along time, orthonormal, per dimension (the matrix is ``scipy.fft.dct(eye, norm='ortho')``,
   applied as a matmul so a batch costs one GEMM);
3. multiply by ``scale`` (10) and round to integers;
4. flatten low frequencies first across dimensions (``[k0 d0, k0 d1, ..., k1 d0, ...]``);
5. map each integer to one unicode character and byte-pair encode the string with a vocabulary of
   ``vocab_size`` tokens trained on the dataset with the ``tokenizers`` library's BPE trainer (offline,
   from scratch; FAST's own release starts from a Hub tokenizer, which cannot be fetched here).

The coefficient alphabet. The reference fits it: from the smallest to the largest rounded coefficient
of the training chunks (its ``min_token``), and at encode time raises coefficients below that minimum
to it; it has no upper clamp and leaves larger values to its byte-level BPE. Ours is the fitted range
widened to at least ``[-coeff_max, coeff_max]`` (the bound for any chunk inside the quantile range,
so such chunks always round-trip within the rounding error), stored in ``coeff_range``. A character
BPE has no byte fallback, so a coefficient outside the alphabet (beyond everything seen in fitting and
beyond the in-range bound) is clamped to its edge at both ends.

Decoding inverts the BPE, divides by the scale, applies the inverse DCT and un-normalises. A token
sequence that is not valid (an unknown id, or a number of coefficients other than ``seq_len *
action_dim``) decodes to zeros (the policy's normalised action space, i.e. the mean action) with a
logged warning, as in FAST, instead of crashing a rollout.

How a chunk tokenizer fits a one-token-per-action interface:

- the chunk at position ``t`` is actions ``t .. t + seq_len - 1`` of the sequence, the tail padded by
  repeating the last action (as LeRobot pads action chunks at episode ends);
- ``codes`` ``(B, S, seq_len * action_dim)`` long: the BPE ids of the chunk starting at each position,
  padded with ``-1``. ``seq_len * action_dim`` is a hard upper bound (BPE never yields more tokens
  than characters), so every batch has the same width;
- ``embeddings`` ``(B, S, embed_dim)``: the mean of learned token embeddings over that chunk's tokens
  (an ``EmbeddingBag``), learned by the policy's loss (the tokenizer's own ``loss`` is a 0-tensor with
  a graph path: nothing here is trained by gradient);
- ``reconstruction`` ``(B, S, action_dim)``: action ``t`` decoded from chunk ``t`` (its first element).

``min_seq_len = seq_len``: a sequence must contain at least one whole chunk; shorter inputs would be
mostly padding and are refused with a :class:`TokenizerInputError`.

Fitted state (percentiles, coefficient alphabet, mean tokens per chunk and the BPE tokenizer JSON as a
``uint8`` buffer) lives in the module's ``state_dict``, so it is saved in the policy's safetensors file;
loading accepts a JSON buffer of any length (``_load_from_state_dict`` resizes it) and rebuilds the
BPE tokenizer (a state saved before the alphabet was fitted gets the alphabet it was built with).
"""

from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import scipy.fft
import torch
from tokenizers import Tokenizer, models, trainers
from torch import Tensor, nn
from tqdm.auto import tqdm

from lerobot_histat.tokenizers.base import (
    ActionTokenizer,
    register_tokenizer,
    TokenizerConfig,
    TokenizerInputError,
    TokenizerOutput,
)
from lerobot_histat.tokenizers.losses import reduce_rows, valid_weights

logger = logging.getLogger(__name__)

# First code point of the coefficient alphabet. 0x100 (Latin Extended-A onwards) has no whitespace or
# control characters, so no normaliser or pre-tokeniser in `tokenizers` can touch them.
CHAR_OFFSET = 0x100
# Percentile ranges narrower than this (constant dimensions) are widened to it.
MIN_RANGE = 1e-6


@dataclass
class FASTConfig(TokenizerConfig):
    # Actions per DCT chunk (FAST's time horizon; the paper's S for this tokenizer: 16 RoboCasa, 30
    # ManiSkill). Sequences shorter than one chunk are refused (min_seq_len).
    seq_len: int = 16
    # BPE vocabulary size (FAST: 1024). Must cover the coefficient alphabet (see `alphabet_size`).
    vocab_size: int = 1024
    # DCT coefficients are multiplied by this before rounding (FAST: 10).
    scale: float = 10.0
    embed_dim: int = 208
    # Quantiles mapped to -1 / +1 by the normalisation (FAST: 1st / 99th percentile).
    low_quantile: float = 0.01
    high_quantile: float = 0.99
    # At most this many chunks are used to train the BPE (sampled with `seed`); quantiles use all data.
    max_fit_chunks: int = 50_000
    # A pair must occur at least this often to become a merge.
    min_frequency: int = 2
    seed: int = 0

    trained_by_policy: ClassVar[bool] = True

    @property
    def min_seq_len(self) -> int:
        return self.seq_len

    @property
    def coeff_max(self) -> int:
        """Bound on |round(scale * c)| for chunks inside the quantile range: orthonormal DCT rows have
        unit norm and |x| <= 1, so |c_k| <= sqrt(seq_len) (Cauchy-Schwarz)."""
        return math.ceil(self.scale * math.sqrt(self.seq_len))

    @property
    def alphabet_size(self) -> int:
        """Smallest coefficient alphabet, ``[-coeff_max, coeff_max]`` (``fit`` may widen it)."""
        return 2 * self.coeff_max + 1

    def __post_init__(self) -> None:
        for name in ("action_dim", "seq_len", "embed_dim", "max_fit_chunks", "min_frequency"):
            if getattr(self, name) < 1:
                raise ValueError(f"FASTConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not self.scale > 0:
            raise ValueError(f"FASTConfig.scale must be > 0, got {self.scale}")
        if not 0.0 <= self.low_quantile < self.high_quantile <= 1.0:
            raise ValueError(
                f"FASTConfig needs 0 <= low_quantile < high_quantile <= 1, got {self.low_quantile}, "
                f"{self.high_quantile}"
            )
        if self.vocab_size < self.alphabet_size:
            raise ValueError(
                f"FASTConfig.vocab_size={self.vocab_size} is smaller than the {self.alphabet_size} rounded DCT "
                f"coefficients of chunks inside the quantile range (scale={self.scale}, seq_len={self.seq_len}); "
                "raise vocab_size or lower scale."
            )


def _normalise(actions: Tensor, q_low: Tensor, q_high: Tensor) -> Tensor:
    """Map ``q_low`` / ``q_high`` to -1 / +1 per dimension (no clipping)."""
    rng = (q_high - q_low).clamp(min=MIN_RANGE)
    return 2.0 * (actions - q_low) / rng - 1.0


def dct_matrix(n: int) -> np.ndarray:
    """Orthonormal DCT-II matrix ``M`` (n, n) with ``scipy.fft.dct(x, norm='ortho') == M @ x``."""
    return scipy.fft.dct(np.eye(n), norm="ortho", axis=0)


@register_tokenizer("fast")
class FASTTokenizer(ActionTokenizer):
    """DCT + BPE chunk tokenizer; see the module docstring for how chunks map onto actions."""

    config_class = FASTConfig
    requires_fit = True

    def __init__(self, config: FASTConfig):
        super().__init__(config)
        d, s = config.action_dim, config.seq_len
        self.register_buffer("q_low", -torch.ones(d))
        self.register_buffer("q_high", torch.ones(d))
        # Smallest and largest coefficient of the alphabet (fitted; see the module docstring).
        self.register_buffer("coeff_range", torch.tensor([-config.coeff_max, config.coeff_max]))
        self.register_buffer("mean_tokens", torch.full((), float(s * d)))
        # The trained BPE tokenizer as UTF-8 JSON bytes; empty until `fit`.
        self.register_buffer("bpe_json", torch.zeros(0, dtype=torch.uint8))
        # Derived from the config, so not saved.
        self.register_buffer("dct", torch.as_tensor(dct_matrix(s), dtype=torch.float32), persistent=False)
        # Row `vocab_size` is the padding row, excluded from the mean.
        self.token_embedding = nn.EmbeddingBag(config.vocab_size + 1, config.embed_dim, mode="mean",
                                               padding_idx=config.vocab_size)
        self._bpe: Tokenizer | None = None
        self._id_coeffs: list[np.ndarray] = []

    # -- properties ---------------------------------------------------------------------------------
    @property
    def embedding_dim(self) -> int:
        return self.config.embed_dim

    @property
    def is_fitted(self) -> bool:
        return self._bpe is not None

    @property
    def alphabet_size(self) -> int:
        """Number of distinct rounded coefficients the BPE alphabet holds."""
        low, high = self.coeff_range.tolist()
        return high - low + 1

    def coefficient_char(self, value: int) -> str:
        """The character that stands for the rounded coefficient ``value`` in the BPE strings."""
        low, high = self.coeff_range.tolist()
        if not low <= value <= high:
            raise ValueError(f"coefficient {value} is outside the alphabet [{low}, {high}]")
        return chr(CHAR_OFFSET + value - low)

    @property
    def max_tokens(self) -> int:
        """Width of ``codes``: BPE never yields more tokens than the ``seq_len * action_dim`` characters."""
        return self.config.seq_len * self.config.action_dim

    @property
    def bpe(self) -> Tokenizer:
        if self._bpe is None:
            raise TokenizerInputError(
                "FASTTokenizer: used before fitting; call tokenizer.fit(actions) on training actions first "
                "(the policy does this from its dataset when it is created)."
            )
        return self._bpe

    # -- numeric pipeline ---------------------------------------------------------------------------
    def normalise(self, actions: Tensor) -> Tensor:
        """Map the fitted quantiles to -1 / +1 (values beyond are kept, as FAST does)."""
        return _normalise(actions, self.q_low, self.q_high)

    def denormalise(self, x: Tensor) -> Tensor:
        rng = (self.q_high - self.q_low).clamp(min=MIN_RANGE)
        return (x + 1.0) * 0.5 * rng + self.q_low

    def chunks(self, x: Tensor) -> Tensor:
        """``(B, T, D)`` -> ``(B, T, seq_len, D)``: the chunk starting at every position, the tail padded
        by repeating the last action."""
        s = self.config.seq_len
        padded = torch.cat([x, x[:, -1:].expand(-1, s - 1, -1)], dim=1)
        return padded.unfold(1, s, 1).transpose(-1, -2)

    def chunk_coefficients(self, chunk_actions: Tensor) -> Tensor:
        """Rounded, scaled DCT coefficients of chunks ``(..., seq_len, D)`` -> ``(..., seq_len, D)``
        (float holding integers), frequency along the second-to-last axis, clamped to the alphabet."""
        q = self._rounded_coefficients(self.normalise(chunk_actions))
        bounds = self.coeff_range.to(q.dtype)
        return torch.maximum(torch.minimum(q, bounds[1]), bounds[0])

    def _rounded_coefficients(self, x: Tensor) -> Tensor:
        """``round(scale * DCT(x))`` of normalised chunks ``(..., seq_len, D)``, not clamped."""
        c = self.config
        x = x.transpose(-1, -2)  # (..., D, S): time last
        # One GEMM (rows = every chunk and dimension) instead of many tiny batched products.
        coeff = (x.reshape(-1, c.seq_len) @ self.dct.to(x.dtype).T).reshape(x.shape).transpose(-1, -2)
        return torch.round(coeff * c.scale)

    def coefficients(self, actions: Tensor) -> Tensor:
        """Coefficients of the chunk starting at every position: ``(B, T, D)`` -> ``(B, T, seq_len, D)``."""
        return self.chunk_coefficients(self.chunks(actions))

    def _to_strings(self, q: np.ndarray, low: int | None = None) -> list[str]:
        """Integer coefficient rows ``(N, L)`` (inside the alphabet starting at ``low``, default the
        fitted one) -> one string per row (one character per coefficient, low frequencies first across
        dimensions)."""
        low = int(self.coeff_range[0]) if low is None else low
        cp = (q.astype(np.int64) - low + CHAR_OFFSET).astype("<u4")
        # A numpy unicode array is UCS-4, so the code points can be viewed as strings without a loop.
        return np.ascontiguousarray(cp).view(f"<U{cp.shape[1]}").ravel().tolist()

    def _tokenize(self, q: Tensor) -> Tensor:
        """Coefficients ``(B, T, S, D)`` -> padded BPE ids ``(B, T, max_tokens)`` long (-1 = padding)."""
        b, t = q.shape[:2]
        strings = self._to_strings(q.reshape(b * t, -1).cpu().numpy())
        # encode_batch_fast skips computing the character offsets, which we do not need.
        encode = getattr(self.bpe, "encode_batch_fast", self.bpe.encode_batch)
        encodings = encode(strings)
        lengths = np.fromiter((len(e.ids) for e in encodings), dtype=np.int64, count=len(encodings))
        flat = np.fromiter(itertools.chain.from_iterable(e.ids for e in encodings), dtype=np.int64,
                           count=int(lengths.sum()))
        ids = np.full((b * t, self.max_tokens), -1, dtype=np.int64)
        ids[np.arange(self.max_tokens)[None, :] < lengths[:, None]] = flat  # row-major fill = per chunk
        return torch.from_numpy(ids).view(b, t, self.max_tokens).to(q.device)

    def embed_codes(self, codes: Tensor) -> Tensor:
        """Mean token embedding per chunk: ``(B, T, n_tokens)`` (-1 = padding) -> ``(B, T, embed_dim)``.

        Only the real tokens are looked up (bags given by offsets), not the padding columns."""
        b, t, _ = codes.shape
        valid = codes >= 0
        ids = codes[valid].clamp(max=self.config.vocab_size)  # unknown ids -> the (zero) padding row
        counts = valid.sum(-1).reshape(-1)
        offsets = torch.zeros_like(counts)
        offsets[1:] = counts.cumsum(0)[:-1]
        return self.token_embedding(ids, offsets).view(b, t, -1)

    # -- interface ----------------------------------------------------------------------------------
    def forward(self, actions: Tensor, timestamps: Tensor | None = None,
                action_is_pad: Tensor | None = None) -> TokenizerOutput:
        self.check_actions(actions, timestamps)
        c = self.config
        with torch.no_grad():
            q = self.coefficients(actions)
            codes = self._tokenize(q)
            # BPE is lossless, so decoding the rounded coefficients directly equals decode(codes);
            # only the first element of each chunk is needed: x_0 = sum_k dct[k, 0] * q_k / scale.
            first = torch.einsum("k,btkd->btd", self.dct[:, 0].to(q.dtype), q) / c.scale
            reconstruction = self.denormalise(first)
            err = (reconstruction - actions).pow(2).mean(-1).reshape(-1)
            recon = float(reduce_rows(err, valid_weights(action_is_pad, *actions.shape[:2], type(self).__name__)))
            n_tok = (codes >= 0).sum(-1).to(err.dtype)
            mean_tok = float(n_tok.mean())
        embeddings = self.embed_codes(codes)
        return TokenizerOutput(
            embeddings=embeddings,
            reconstruction=reconstruction,
            loss=embeddings.sum() * 0.0,  # nothing learned by gradient here; keeps a graph path
            losses={},
            metrics={
                "recon_mse": recon,
                "tokens_per_chunk": mean_tok,
                "compression_ratio": self.max_tokens / max(mean_tok, 1e-9),
            },
            codes=codes,
        )

    def encode(self, actions: Tensor, timestamps: Tensor | None = None) -> Tensor:
        self.check_actions(actions, timestamps)
        with torch.no_grad():
            codes = self._tokenize(self.coefficients(actions))
        return self.embed_codes(codes)

    def decode(self, codes_or_embeddings: Tensor) -> Tensor:
        """Action ``t`` of each sequence from the tokens of chunk ``t``: ``(B, T, n_tokens)`` -> ``(B, T, D)``."""
        codes = codes_or_embeddings
        if codes.dtype.is_floating_point or codes.ndim != 3:
            raise ValueError(
                "FASTTokenizer.decode expects integer token ids of shape (batch, seq_len, n_tokens) padded "
                f"with -1, got {codes.dtype} {tuple(codes.shape)}; pass TokenizerOutput.codes."
            )
        b, t, n = codes.shape
        chunk = self.decode_chunks(codes.reshape(b * t, n))  # (B*T, S, D)
        return chunk[:, 0].reshape(b, t, -1)

    def decode_chunks(self, token_ids: Tensor | list[list[int]]) -> Tensor:
        """Whole action chunks ``(N, seq_len, D)`` from N token id rows (``-1`` entries are padding).

        An invalid row (unknown id or wrong coefficient count) decodes to zeros with a warning."""
        c = self.config
        self.bpe  # raises the clear error if unfitted
        rows = token_ids.tolist() if isinstance(token_ids, Tensor) else token_ids
        coeffs = np.zeros((len(rows), c.seq_len * c.action_dim), dtype=np.float32)
        valid = np.zeros(len(rows), dtype=bool)
        n_vocab = len(self._id_coeffs)
        for i, row in enumerate(rows):
            ids = [j for j in row if j >= 0]
            if any(j >= n_vocab for j in ids):
                logger.warning("FASTTokenizer.decode: chunk %d has token ids outside the vocabulary of %d; "
                               "decoding it to zeros", i, n_vocab)
                continue
            vals = np.concatenate([self._id_coeffs[j] for j in ids]) if ids else np.zeros(0)
            if vals.size != coeffs.shape[1]:
                logger.warning("FASTTokenizer.decode: chunk %d has %d coefficients, expected %d "
                               "(seq_len * action_dim); decoding it to zeros", i, vals.size, coeffs.shape[1])
                continue
            coeffs[i] = vals
            valid[i] = True
        device, dtype = self.q_low.device, self.q_low.dtype
        q = torch.from_numpy(coeffs).to(device, dtype).view(-1, c.seq_len, c.action_dim)
        x = torch.einsum("ks,nkd->nsd", self.dct.to(dtype), q) / c.scale  # inverse DCT (M^T)
        out = self.denormalise(x)
        return torch.where(torch.from_numpy(valid).to(device)[:, None, None], out, torch.zeros_like(out))

    # -- fitting ------------------------------------------------------------------------------------
    @torch.no_grad()
    def fit(self, actions: Tensor, episode_index: Tensor | None = None) -> None:
        """Fit the quantiles on all actions ``(N, action_dim)`` and train the BPE on chunks that stay
        inside one episode (``episode_index`` ``(N,)``; all one episode if omitted)."""
        c = self.config
        a = torch.as_tensor(actions).detach().cpu().to(torch.float64)
        if a.ndim != 2 or a.shape[-1] != c.action_dim or a.shape[0] < 1:
            raise TokenizerInputError(
                f"FASTTokenizer.fit: expected actions of shape (N >= 1, {c.action_dim}), got {tuple(a.shape)}; "
                "flatten episodes with actions.reshape(-1, action_dim)."
            )
        if not torch.isfinite(a).all():
            raise TokenizerInputError("FASTTokenizer.fit: actions contain NaN or inf; clean the dataset first.")
        ep = np.zeros(a.shape[0], np.int64) if episode_index is None else np.asarray(torch.as_tensor(episode_index))
        if ep.shape != (a.shape[0],):
            raise TokenizerInputError(
                f"FASTTokenizer.fit: episode_index must have shape ({a.shape[0]},), got {tuple(ep.shape)}"
            )
        a_np = a.numpy()
        lo, hi = np.quantile(a_np, [c.low_quantile, c.high_quantile], axis=0)
        narrow = np.nonzero(hi - lo < MIN_RANGE)[0].tolist()
        if narrow:
            logger.warning("FASTTokenizer.fit: dimensions %s have (almost) no spread; using range %g", narrow,
                           MIN_RANGE)
        # Chunks start at every action and stay in their episode (tail padded with its last action).
        order = np.argsort(ep, kind="stable")
        a_np, ep = a_np[order], ep[order]
        ends = np.searchsorted(ep, ep, side="right")  # exclusive end of each row's episode
        starts = np.arange(a_np.shape[0])
        if starts.size > c.max_fit_chunks:
            starts = np.sort(np.random.default_rng(c.seed).choice(starts, c.max_fit_chunks, replace=False))
        idx = np.minimum(starts[:, None] + np.arange(c.seq_len)[None], ends[starts][:, None] - 1)

        # Everything is computed in locals; the tokenizer's state changes only once all has succeeded.
        dtype, device = self.q_low.dtype, self.q_low.device
        lo_t, hi_t = (torch.as_tensor(v, dtype=dtype, device=device) for v in (lo, hi))
        chunk_actions = torch.as_tensor(a_np[idx], dtype=dtype, device=device)  # (M, S, D)
        q = self._rounded_coefficients(_normalise(chunk_actions, lo_t, hi_t)).reshape(len(starts), -1)
        # The alphabet: the fitted coefficient range (as FAST), at least the in-range bound.
        low = min(-c.coeff_max, int(q.min()))
        high = max(c.coeff_max, int(q.max()))
        if high - low + 1 > c.vocab_size:
            raise TokenizerInputError(
                f"FASTTokenizer.fit: the rounded DCT coefficients of the training chunks span [{low}, {high}], "
                f"{high - low + 1} values, more than vocab_size={c.vocab_size}; raise "
                "--policy.tokenizer.vocab_size or lower --policy.tokenizer.scale (or check the normalisation: "
                "actions far outside their 1st-99th percentile range make large coefficients)."
            )
        strings = self._to_strings(q.cpu().numpy(), low)
        alphabet = [chr(CHAR_OFFSET + i) for i in range(high - low + 1)]
        bpe = Tokenizer(models.BPE())
        trainer = trainers.BpeTrainer(vocab_size=c.vocab_size, min_frequency=c.min_frequency,
                                      initial_alphabet=alphabet, show_progress=False, special_tokens=[])
        bpe.train_from_iterator(tqdm(strings, desc="FAST: training BPE", leave=False, disable=None), trainer,
                                length=len(strings))
        json_buffer = self._json_buffer(bpe.to_str())
        n_tok = float(np.mean([len(e.ids) for e in bpe.encode_batch(strings)]))
        table = self._coefficient_table(bpe, low, high)

        self.q_low.copy_(lo_t)
        self.q_high.copy_(hi_t)
        self.coeff_range.copy_(torch.tensor([low, high]))
        self._bpe, self._id_coeffs = bpe, table
        self._buffers["bpe_json"] = json_buffer
        self.mean_tokens.fill_(n_tok)
        n_merges = bpe.get_vocab_size() - (high - low + 1)
        if n_merges <= 0:
            logger.warning("FASTTokenizer.fit: BPE learned no merges (too little data?); tokens = coefficients")
        logger.info("FAST fitted on %d actions / %d chunks: alphabet [%d, %d], vocab %d (%d merges), %.1f tokens "
                    "per chunk of %d coefficients", a.shape[0], len(strings), low, high, bpe.get_vocab_size(),
                    n_merges, n_tok, self.max_tokens)

    # -- state --------------------------------------------------------------------------------------
    def _json_buffer(self, text: str) -> Tensor:
        data = np.frombuffer(text.encode("utf-8"), dtype=np.uint8).copy()
        return torch.from_numpy(data).to(self.q_low.device)

    def _coefficient_table(self, bpe: Tokenizer, low: int, high: int) -> list[np.ndarray]:
        """The id -> coefficients table ``decode`` uses, for an alphabet ``[low, high]``."""
        c = self.config
        if bpe.get_vocab_size() > c.vocab_size:
            raise ValueError(f"FAST BPE vocabulary has {bpe.get_vocab_size()} tokens, more than vocab_size="
                             f"{c.vocab_size}; the saved tokenizer does not match this config.")
        table: list[np.ndarray] = [np.zeros(0)] * bpe.get_vocab_size()
        for tok, i in bpe.get_vocab().items():
            cp = np.frombuffer(tok.encode("utf-32-le"), dtype="<u4").astype(np.int64)
            vals = cp - CHAR_OFFSET + low
            if ((vals < low) | (vals > high)).any():
                raise ValueError(f"FAST BPE token {i} holds characters outside the coefficient alphabet "
                                 f"[{low}, {high}]; the saved tokenizer does not match this config (scale / seq_len).")
            table[i] = vals.astype(np.float32)
        return table

    def _set_bpe(self, bpe: Tokenizer) -> None:
        """Install a BPE tokenizer (alphabet from ``coeff_range``) and its decode table."""
        low, high = self.coeff_range.tolist()
        table = self._coefficient_table(bpe, low, high)
        self._bpe, self._id_coeffs = bpe, table

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys,
                              unexpected_keys, error_msgs):
        # The JSON buffer's length depends on the fitted tokenizer: resize ours to the incoming one so
        # the default loader's shape check passes, then rebuild the BPE from it.
        key = prefix + "bpe_json"
        if key in state_dict and prefix + "coeff_range" not in state_dict:
            # Saved before the alphabet was fitted: it was always [-coeff_max, coeff_max].
            state_dict[prefix + "coeff_range"] = torch.tensor([-self.config.coeff_max, self.config.coeff_max])
        if key in state_dict:
            self._buffers["bpe_json"] = torch.zeros(state_dict[key].shape, dtype=torch.uint8,
                                                    device=self.bpe_json.device)
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys,
                                      unexpected_keys, error_msgs)
        if key in state_dict:
            raw = bytes(self.bpe_json.cpu().numpy().tobytes())
            if not raw:
                self._bpe, self._id_coeffs = None, []
                return
            try:
                bpe = Tokenizer.from_str(raw.decode("utf-8"))
            except Exception as e:  # noqa: BLE001 - tokenizers raises a bare Exception
                error_msgs.append(f"{key}: not a valid FAST BPE tokenizer JSON ({e}); re-fit the tokenizer")
                return
            try:
                self._set_bpe(bpe)
            except ValueError as e:
                error_msgs.append(f"{key}: {e}")

    # -- cost ---------------------------------------------------------------------------------------
    def flops_per_action(self, training: bool) -> int:
        """FLOPs per action. Each action starts its own chunk, so per action: normalisation (4 per
        dimension), the DCT as a matmul ``(S x S) @ (S x D)`` = ``2 S^2 D``, scale + round (2 per
        coefficient), and the embedding-bag mean over the chunk's tokens (``mean_tokens * embed_dim``
        additions, using the token count measured at fit). The training step adds the first-element
        inverse DCT of the reconstruction (``2 S D``) and the embedding backward (a scatter of
        ``mean_tokens * embed_dim``). The byte-pair encoding itself is string work, not FLOPs: it is
        *not* counted here (the benchmark reports its time separately)."""
        c = self.config
        s, d = c.seq_len, c.action_dim
        tok = int(round(float(self.mean_tokens)))
        fwd = 4 * d + 2 * s * s * d + 2 * s * d + tok * c.embed_dim
        if not training:
            return fwd
        return fwd + 2 * s * d + tok * c.embed_dim
