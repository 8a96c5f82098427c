"""The pipeline the quantized-autoencoder tokenizers share: HiST-AT, LipVQ-VAE, VQ-VAE, LFQ-VAE.

Per action (rows of the ``(B*S, action_dim)`` batch, as eq. 3 and after)::

    x -> encoder -> project -> quantize (one or more levels) -> decoder -> x^

:class:`QuantizedAutoencoder` owns that skeleton and everything around it: input checks, padding
weights, the spatial reconstruction loss, collecting every part's loss terms (each part owns its
weights, see :mod:`~lerobot_histat.tokenizers.losses`), metrics, the ``TokenizerOutput``, the
loss-free ``encode`` path, ``decode`` from codes and the FLOP counting rule. A tokenizer says only
what differs:

- ``_build_latent()``: its projection (``project``) and quantizer level(s) (``quantizers``);
- ``embedding_dim``: the width of what the decoder reads (= the per-action embedding);
- optionally ``quantize`` / ``_encode_rows`` / ``_decoder_input_from_codes`` for more than one level,
  ``_build_heads`` / ``add_head_losses`` for extra decoders, and ``regularised`` for Lipschitz nets
  whose bound is a loss term.

The flat tokenizers (:mod:`vq`, :mod:`lfq`, :mod:`lipvq`) use the defaults: one quantizer
``self.quantizer``; HiST-AT (:mod:`histat`) composes two VQ levels, ``f_psi``, ``f_omega`` and a
temporal decoder on top.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from lerobot_histat.tokenizers.base import ActionTokenizer, TokenizerConfig, TokenizerOutput, check_codes
from lerobot_histat.tokenizers.layers import build_mlp
from lerobot_histat.tokenizers.lipschitz import LipschitzLinear, LipschitzMLP
from lerobot_histat.tokenizers.losses import LossBook, LossPart, reduce_rows, sq_norm_rows, valid_weights
from lerobot_histat.tokenizers.quantize import CODEBOOK_INITS


def matmul_macs(module: nn.Module) -> int:
    """Multiply-adds per input row of every linear layer inside ``module`` (``nn.Linear`` and
    :class:`~lerobot_histat.tokenizers.lipschitz.LipschitzLinear`), the unit of the FLOP counting rule
    in :meth:`QuantizedAutoencoder.flops_per_action`."""
    return sum(m.in_features * m.out_features for m in module.modules()
               if isinstance(m, (nn.Linear, LipschitzLinear)))


@dataclass
class AutoencoderConfig(TokenizerConfig):
    """Encoder ``Linear(A, d1)-GELU-...-Linear(., dn)-GELU``; the decoder mirrors it."""

    encoder_dims: list[int] = field(default_factory=lambda: [64, 128])

    def __post_init__(self) -> None:
        if not self.encoder_dims or min(self.encoder_dims) < 1:
            raise ValueError(f"{type(self).__name__}.encoder_dims must be a non-empty list of sizes >= 1, "
                             f"got {self.encoder_dims}")


@dataclass
class CodebookConfig(AutoencoderConfig):
    """Settings of learned L2 codebooks (:class:`~lerobot_histat.tokenizers.quantize.VectorQuantizer`)."""

    codebook_init: str = "random"
    # Dead-code re-seeding: a code whose EMA usage share falls below this fraction of a uniform share
    # is replaced by a random batch latent (0 disables), so that the codebook stays in use: without it
    # HiST-AT's codebooks collapse to a few codes. Decay 0.8 as HVQ (evidence: docs/tokenizers.md).
    dead_code_threshold: float = 0.1
    ema_decay: float = 0.8

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.codebook_init not in CODEBOOK_INITS:
            raise ValueError(f"{type(self).__name__}.codebook_init={self.codebook_init!r} is not one of "
                             f"{CODEBOOK_INITS}")

    def codebook_kwargs(self) -> dict:
        """Keyword arguments of ``VectorQuantizer`` for these settings."""
        return dict(dead_code_threshold=self.dead_code_threshold, ema_decay=self.ema_decay,
                    init=self.codebook_init)


@dataclass
class Quantized:
    """Result of the quantize stage for ``N`` rows."""

    decoder_input: Tensor  # (N, embedding_dim): what the spatial decoder reads, returned as embeddings
    codes: Tensor  # (N, n_levels) long
    parts: dict[str, Tensor] = field(default_factory=dict)  # named latents extra heads may read


class QuantizedAutoencoder(ActionTokenizer):
    """Encoder -> projection -> quantizer level(s) -> decoder; see the module docstring."""

    config: AutoencoderConfig
    project: nn.Module
    quantizer: nn.Module

    def __init__(self, config: AutoencoderConfig):
        super().__init__(config)
        c = config
        # Built in this order so a seeded init draws the same numbers as the tokenizers always did.
        self.encoder = build_mlp([c.action_dim, *c.encoder_dims], final_activation="gelu")
        self._build_latent()
        self.decoder = build_mlp([self.embedding_dim, *reversed(c.encoder_dims), c.action_dim])
        self._build_heads()

    # -- what a tokenizer provides --------------------------------------------------------------------
    def _build_latent(self) -> None:
        """Create ``self.project`` and the quantizer level(s) (default attribute: ``self.quantizer``)."""
        raise NotImplementedError

    def _build_heads(self) -> None:
        """Create decoders besides the spatial one (none by default)."""

    @property
    def quantizers(self) -> list[nn.Module]:
        """Quantizer levels in order (each has ``n_codes``, ``lookup``, ``quantize``, ``search_macs``,
        ``loss_macs``)."""
        return [self.quantizer]

    @property
    def regularised(self) -> dict[str, LipschitzMLP]:
        """Lipschitz networks whose ``regulariser()`` joins the loss, by loss-name suffix."""
        return {}

    @property
    def recon_weight(self) -> float:
        """Weight of the spatial reconstruction loss ``spat`` (HiST-AT's lambda_spat)."""
        return 1.0

    @property
    def n_levels(self) -> int:
        return len(self.quantizers)

    # -- stages (override for more than one level) ----------------------------------------------------
    def quantize(self, latents: Tensor, weights: Tensor | None, book: LossBook) -> Quantized:
        """Quantize the projected rows, adding the quantizers' loss parts to ``book``."""
        out = self.quantizer(latents, weights)
        book.add(out)
        return Quantized(out.quantized, out.indices[:, None])

    def add_head_losses(self, z: Quantized, timestamps: Tensor | None, batch_shape: tuple[int, int],
                        weights: Tensor | None, book: LossBook) -> None:
        """Loss parts of extra heads (none by default)."""

    def _encode_rows(self, latents: Tensor, with_codes: bool) -> tuple[Tensor, Tensor | None]:
        """``(decoder input, codes)`` of projected rows without loss bookkeeping."""
        q, indices = self.quantizer.quantize(latents)
        return q, indices[:, None]

    def _decoder_input_from_codes(self, codes: Tensor) -> Tensor:
        """What the decoder reads, rebuilt from codes ``(N, n_levels)``."""
        return self.quantizer.lookup(codes[:, 0])

    # -- the interface --------------------------------------------------------------------------------
    def forward(self, actions: Tensor, timestamps: Tensor | None = None,
                action_is_pad: Tensor | None = None) -> TokenizerOutput:
        self.check_actions(actions, timestamps)
        b, s, a = actions.shape
        x = actions.reshape(b * s, a)
        w = valid_weights(action_is_pad, b, s, type(self).__name__)
        book = LossBook()
        z = self.quantize(self.project(self.encoder(x)), w, book)
        recon = self.decoder(z.decoder_input)
        book.add(LossPart.single("spat", reduce_rows(sq_norm_rows(recon - x), w), self.recon_weight))
        self.add_head_losses(z, timestamps, (b, s), w, book)
        for suffix, net in self.regularised.items():
            book.add(net.regulariser(), suffix)
        with torch.no_grad():
            book.metric("recon_mse", reduce_rows((recon - x).pow(2).mean(-1), w))
        return TokenizerOutput(embeddings=z.decoder_input.reshape(b, s, -1),
                               reconstruction=recon.reshape(b, s, a), loss=book.total, losses=book.losses,
                               metrics=book.metrics(), codes=z.codes.reshape(b, s, -1))

    def encode_with_codes(self, actions: Tensor, timestamps: Tensor | None = None,
                          with_codes: bool = True) -> tuple[Tensor, Tensor | None]:
        """Embeddings ``(B, S, embedding_dim)`` and codes ``(B, S, n_levels)`` (``None`` unless
        ``with_codes``) without loss bookkeeping or codebook maintenance; straight-through when autograd
        is on."""
        self.check_actions(actions, timestamps)
        b, s, a = actions.shape
        emb, codes = self._encode_rows(self.project(self.encoder(actions.reshape(b * s, a))), with_codes)
        return emb.reshape(b, s, -1), (codes.reshape(b, s, -1) if with_codes else None)

    def encode(self, actions: Tensor, timestamps: Tensor | None = None) -> Tensor:
        return self.encode_with_codes(actions, timestamps, with_codes=False)[0]

    def decode(self, codes: Tensor) -> Tensor:
        check_codes(type(self).__name__, codes, self.n_levels, tuple(q.n_codes for q in self.quantizers))
        b, s, _ = codes.shape
        dec_in = self._decoder_input_from_codes(codes.reshape(b * s, -1))
        return self.decoder(dec_in).reshape(b, s, self.config.action_dim)

    def flops_per_action(self, training: bool = False) -> int:
        """FLOPs per action, counted as 2 x multiply-adds of the matrix products.

        Counting rule (all quantized autoencoders): every linear layer costs ``in*out`` MACs per action
        and a nearest-code search ``D*K``; elementwise work, weight normalisation (once per batch) and
        lookups are not counted. ``training=False`` is :meth:`encode` as it runs without autograd:
        encoder, projection and the first level's search (HiST-AT evaluates its later levels once per
        batch on the sub-codes, not per action). ``training=True`` is one training step: 3x (forward +
        backward) the MACs of every linear layer of the tokenizer and of differentiated loss terms
        (LFQ's entropy logits), plus every level's search once (no gradient flows through it).
        """
        levels = self.quantizers
        if not training:
            return 2 * (matmul_macs(self.encoder) + matmul_macs(self.project) + levels[0].search_macs)
        trainable = matmul_macs(self) + sum(q.loss_macs for q in levels)
        return 2 * (3 * trainable + sum(q.search_macs for q in levels))
