"""HiST-AT: the hierarchical spatiotemporal action tokenizer (paper Section III-B/C).

Per action ``x`` (rows of the ``(B*S, action_dim)`` batch)::

    v   = f_theta(x)                 encoder, Linear(A,64)-GELU-Linear(64,128)-GELU
    v'  = sigmoid(f_psi(v))          Lipschitz layer (eq. 2) to D_latent = 208, sigmoid as LipVQ-VAE
    q^Z = Z[argmin_j ||v' - z_j||]   level 1, alpha*K = 64 sub-action codes (straight-through)
    q^Z'= f_omega(q^Z)               Lipschitz network (default: one Lipschitz linear layer, see below)
    q^A = A[argmin_i ||q^Z' - a_i||] level 2, K = 16 action codes (straight-through)
    x^  = spatial_decoder(q^A)       Linear(208,64)-GELU-Linear(64,128)-GELU-Linear(128,A)
    t^  = temporal_decoder(q^Z')     MLP with two hidden layers and a sigmoid output

Losses (eqs. 5-9, squared L2 per action averaged over the non-padded actions)::

    L = lambda_vq (L_commit_Z + L_codebook_Z + L_commit_A + L_codebook_A)
      + lambda_spat L_spat + lambda_temp L_temp + lambda_reg (L_reg_Z + L_reg_A)

with ``L_commit_Z = ||v' - sg(q^Z)||^2``, ``L_commit_A = ||q^Z' - sg(q^A)||^2``,
``L_codebook_Z = ||sg(v') - q^Z||^2``, ``L_codebook_A = ||sg(q^Z') - q^A||^2``, and
``L_reg_Z``/``L_reg_A`` the product of the ``softplus(c)`` bounds of ``f_psi``/``f_omega``.
Straight-through estimators at both levels let ``L_spat`` and ``L_temp`` train the encoder, ``f_psi``
and ``f_omega``.

Choices the paper leaves open (documented defaults):

- ``lambda_reg = 1e-4``: the regulariser is a product of bounds of order 5-10 at initialisation; Liu
  et al. use weights between 1e-6 and 1e-4. A large weight shrinks the bounds, and since every row of
  a paper-mode layer has absolute sum exactly ``softplus(c)`` this contracts all latents towards one
  point (collapsing code usage); 1e-4 keeps a gentle pull.
- ``omega_depth = 1``: ``f_omega`` is one 208->208 Lipschitz linear layer (deeper: ReLU between
  layers, no final activation). One layer is the cheapest Lipschitz map and is enough to move the
  64 sub-action codes into the space that codebook A clusters.
- IV-A calls the codebooks "lookup-free" while III-B defines nearest-code L2 quantization; we follow
  III-B (and the issue) with learned L2 codebooks.
- Dead-code re-seeding (see :class:`~lerobot_histat.tokenizers.quantize.VectorQuantizer`) is on by
  default at both levels; the codebooks are randomly initialised as the paper says
  (``codebook_init="batch"`` seeds them from the first batch instead).

Ablation switches: ``hierarchical=False`` drops ``f_omega`` and codebook A (a single level with the
``n_sub_codes`` codebook: LipVQ-VAE plus a temporal head; both decoders then read ``Q^Z`` and the
``temporal_input``/``spatial_input`` fields are ignored); ``temporal_reconstruction=False`` drops the
temporal decoder; ``temporal_input`` in ``qz | qz_prime | qa``; ``spatial_input`` in
``qa | qz_prime | both`` (``both`` concatenates ``[Q^Z', Q^A]``).

Codes are ``(B, S, 2)`` long ``[z_index, a_index]`` (``(B, S, 1)`` when not hierarchical). The
embeddings are what the spatial decoder reads. :meth:`decode` rebuilds that input from the codes:
``Q^A = A[a_index]``; ``Q^Z' = f_omega(Z[z_index])`` for ``qz_prime``/``both``; then decodes.

Timestamps: ``timestamp_mode="episode"`` (default) uses the caller's timestamps (the policy passes
``frame_index / (episode_length - 1)``) and refuses a training pass without them;
``timestamp_mode="chunk"`` uses ``i / (S - 1)`` when no timestamps are passed.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import torch
from torch import Tensor
from torch.nn import functional as F

from lerobot_histat.tokenizers import register_tokenizer
from lerobot_histat.tokenizers.base import (
    ActionTokenizer,
    TokenizerConfig,
    TokenizerInputError,
    TokenizerOutput,
)
from lerobot_histat.tokenizers.layers import (
    build_mlp,
    chunk_positions,
    matmul_macs,
    reduce_rows,
    sq_norm_rows,
    valid_weights,
)
from lerobot_histat.tokenizers.lipschitz import LIPSCHITZ_MODES, LipschitzMLP
from lerobot_histat.tokenizers.quantize import CODEBOOK_INITS, VectorQuantizer

logger = logging.getLogger(__name__)

TEMPORAL_INPUTS = ("qz", "qz_prime", "qa")
SPATIAL_INPUTS = ("qa", "qz_prime", "both")
TIMESTAMP_MODES = ("episode", "chunk")


def check_codes(name: str, codes: Tensor, n_levels: int, sizes: tuple[int, ...]) -> None:
    """Validate a ``(B, S, n_levels)`` long code tensor before decoding it."""
    if not isinstance(codes, Tensor) or codes.ndim != 3 or codes.shape[-1] != n_levels:
        shape = tuple(codes.shape) if isinstance(codes, Tensor) else type(codes).__name__
        raise TokenizerInputError(f"{name}.decode expects codes of shape (batch, seq_len, {n_levels}), got "
                                  f"{shape}; pass the `codes` that forward() returned.")
    if codes.dtype.is_floating_point:
        raise TokenizerInputError(f"{name}.decode expects integer codes, got {codes.dtype}; pass `codes`, "
                                  "not `embeddings`.")
    for level, size in enumerate(sizes):
        c = codes[..., level]
        if c.numel() and (c.min() < 0 or c.max() >= size):
            raise TokenizerInputError(
                f"{name}.decode: level-{level} codes must lie in [0, {size}), got "
                f"[{int(c.min())}, {int(c.max())}]; were they made by another tokenizer?"
            )


@dataclass
class HiSTATConfig(TokenizerConfig):
    """HiST-AT settings; defaults follow the paper's Section IV-A (see the module docstring)."""

    encoder_dims: list[int] = field(default_factory=lambda: [64, 128])
    latent_dim: int = 208
    n_sub_codes: int = 64  # alpha * K, codebook Z
    n_codes: int = 16  # K, codebook A
    hierarchical: bool = True
    temporal_reconstruction: bool = True
    temporal_input: str = "qz_prime"
    spatial_input: str = "qa"
    timestamp_mode: str = "episode"
    temporal_hidden_dim: int = 64
    omega_depth: int = 1
    lipschitz_mode: str = "paper"  # "paper" (eq. 2) or "liu" (min(1, softplus(c)/row_sum))
    lambda_vq: float = 0.25
    lambda_spat: float = 1.0
    lambda_temp: float = 0.02
    lambda_reg: float = 1e-4
    codebook_init: str = "random"
    # Dead-code re-seeding: a code whose EMA usage share falls below this fraction of a uniform share
    # is replaced by a random batch latent (0 disables). Decay 0.8 as HVQ. On the synthetic data of
    # tests/test_vq_tokenizers.py thresholds 0.05-0.2 differed within seed noise; 0 (off) collapsed
    # HiST-AT to 4 of 64 / 3 of 16 codes and doubled its reconstruction error.
    dead_code_threshold: float = 0.1
    ema_decay: float = 0.8

    def __post_init__(self) -> None:
        for name, value, allowed in (
            ("temporal_input", self.temporal_input, TEMPORAL_INPUTS),
            ("spatial_input", self.spatial_input, SPATIAL_INPUTS),
            ("timestamp_mode", self.timestamp_mode, TIMESTAMP_MODES),
            ("lipschitz_mode", self.lipschitz_mode, LIPSCHITZ_MODES),
            ("codebook_init", self.codebook_init, CODEBOOK_INITS),
        ):
            if value not in allowed:
                raise ValueError(f"HiSTATConfig.{name}={value!r} is not one of {allowed}")
        if self.omega_depth < 1:
            raise ValueError(f"HiSTATConfig.omega_depth must be >= 1, got {self.omega_depth}")


@register_tokenizer("histat")
class HiSTATTokenizer(ActionTokenizer):
    config_class = HiSTATConfig
    config: HiSTATConfig

    def __init__(self, config: HiSTATConfig):
        super().__init__(config)
        c = config
        self.encoder = build_mlp([c.action_dim, *c.encoder_dims], final_activation="gelu")
        self.f_psi = LipschitzMLP([c.encoder_dims[-1], c.latent_dim], final_activation="sigmoid",
                                  mode=c.lipschitz_mode)
        vq_kwargs = dict(dead_code_threshold=c.dead_code_threshold, ema_decay=c.ema_decay,
                         init=c.codebook_init)
        self.quant_z = VectorQuantizer(c.latent_dim, c.n_sub_codes, **vq_kwargs)
        if c.hierarchical:
            self.f_omega = LipschitzMLP([c.latent_dim] * (c.omega_depth + 1), hidden_activation="relu",
                                        mode=c.lipschitz_mode)
            self.quant_a = VectorQuantizer(c.latent_dim, c.n_codes, **vq_kwargs)
        self.spatial_input = c.spatial_input if c.hierarchical else "qz"
        dec_in = 2 * c.latent_dim if self.spatial_input == "both" else c.latent_dim
        self.decoder = build_mlp([dec_in, *reversed(c.encoder_dims), c.action_dim])
        self.temporal_input = c.temporal_input if c.hierarchical else "qz"
        if c.temporal_reconstruction:
            h = c.temporal_hidden_dim
            self.temporal_decoder = build_mlp([c.latent_dim, h, h, 1], final_activation="sigmoid")

    @property
    def embedding_dim(self) -> int:
        return 2 * self.config.latent_dim if self.spatial_input == "both" else self.config.latent_dim

    @property
    def n_levels(self) -> int:
        return 2 if self.config.hierarchical else 1

    # -- helpers --------------------------------------------------------------------------------------
    def _decoder_input(self, qz: Tensor, qz_prime: Tensor | None, qa: Tensor | None) -> Tensor:
        if self.spatial_input == "qz":
            return qz
        if self.spatial_input == "qa":
            return qa
        if self.spatial_input == "qz_prime":
            return qz_prime
        return torch.cat([qz_prime, qa], dim=-1)

    def _targets(self, timestamps: Tensor | None, b: int, s: int, like: Tensor) -> Tensor:
        if timestamps is None:
            if self.config.timestamp_mode == "episode":
                raise TokenizerInputError(
                    "HiSTATTokenizer: temporal reconstruction needs timestamps (batch, seq_len) in [0, 1] "
                    "(frame_index / (episode_length - 1)); pass them, or set "
                    "--policy.tokenizer.timestamp_mode=chunk to use positions in the chunk, or "
                    "--policy.tokenizer.temporal_reconstruction=false."
                )
            return chunk_positions(b, s, like.device, like.dtype).reshape(-1)
        return timestamps.to(like.dtype).reshape(-1)

    # -- the three operations -------------------------------------------------------------------------
    def forward(self, actions: Tensor, timestamps: Tensor | None = None,
                action_is_pad: Tensor | None = None) -> TokenizerOutput:
        self.check_actions(actions, timestamps)
        c = self.config
        b, s, a = actions.shape
        x = actions.reshape(b * s, a)
        w = valid_weights(action_is_pad, b, s, type(self).__name__)

        v = self.f_psi(self.encoder(x))  # V'
        out_z = self.quant_z(v, w)
        qz = out_z.quantized
        losses: dict[str, Tensor] = {"commit_z": out_z.commit_loss, "codebook_z": out_z.codebook_loss}
        qz_prime = qa = None
        codes = out_z.indices[:, None]
        if c.hierarchical:
            qz_prime = self.f_omega(qz)
            out_a = self.quant_a(qz_prime, w)
            qa = out_a.quantized
            losses.update(commit_a=out_a.commit_loss, codebook_a=out_a.codebook_loss)
            codes = torch.stack([out_z.indices, out_a.indices], dim=1)

        dec_in = self._decoder_input(qz, qz_prime, qa)
        recon = self.decoder(dec_in)
        losses["spat"] = reduce_rows(sq_norm_rows(recon - x), w)
        if c.temporal_reconstruction:
            t_in = {"qz": qz, "qz_prime": qz_prime, "qa": qa}[self.temporal_input]
            t_hat = self.temporal_decoder(t_in).squeeze(-1)
            target = self._targets(timestamps, b, s, t_hat)
            losses["temp"] = reduce_rows((t_hat - target).pow(2), w)
        losses["reg_z"] = self.f_psi.lipschitz_bound()
        if c.hierarchical:
            losses["reg_a"] = self.f_omega.lipschitz_bound()

        vq = sum(v_ for k, v_ in losses.items() if k.startswith(("commit", "codebook")))
        loss = c.lambda_vq * vq + c.lambda_spat * losses["spat"]
        if "temp" in losses:
            loss = loss + c.lambda_temp * losses["temp"]
        loss = loss + c.lambda_reg * (losses["reg_z"] + losses.get("reg_a", 0.0))

        with torch.no_grad():
            metrics = {
                "recon_mse": float(reduce_rows((recon - x).pow(2).mean(-1), w)),
                "usage_z": float(out_z.usage), "perplexity_z": float(out_z.perplexity),
                "lipschitz_z": float(losses["reg_z"]),
            }
            if c.hierarchical:
                metrics.update(usage_a=float(out_a.usage), perplexity_a=float(out_a.perplexity),
                               lipschitz_a=float(losses["reg_a"]))
            if "temp" in losses:
                metrics["temp_mse"] = float(losses["temp"])
        return TokenizerOutput(
            embeddings=dec_in.reshape(b, s, -1), reconstruction=recon.reshape(b, s, a), loss=loss,
            losses=losses, metrics=metrics, codes=codes.reshape(b, s, -1),
        )

    def _code_table(self) -> tuple[Tensor, Tensor, Tensor]:
        """``f_omega`` and the level-2 assignment depend only on which of the ``n_sub_codes`` codes was
        chosen, so they can be evaluated once per sub-code: returns ``Q^Z'`` of every sub-code
        ``(n_sub, D)``, its level-2 index ``(n_sub,)`` and ``Q^A`` ``(n_sub, D)``."""
        qz_prime = self.f_omega(self.quant_z.codebook)
        a_idx = self.quant_a.nearest(qz_prime)
        return qz_prime, a_idx, self.quant_a.lookup(a_idx)

    def encode_with_codes(self, actions: Tensor, timestamps: Tensor | None = None,
                          with_codes: bool = True) -> tuple[Tensor, Tensor | None]:
        """Embeddings ``(B, S, embedding_dim)`` and codes ``(B, S, n_levels)`` without loss bookkeeping.

        Without autograd (inference) the hierarchy is evaluated through the per-sub-code table of
        :meth:`_code_table` (exact: same codes and embeddings, but ``f_omega`` runs on 64 codebook rows
        instead of every action). With autograd on it runs the straight-through path of ``forward``.
        """
        self.check_actions(actions, timestamps)
        b, s, a = actions.shape
        x = actions.reshape(b * s, a)
        v = self.f_psi(self.encoder(x))
        z_idx = self.quant_z.nearest(v)
        if not self.config.hierarchical:
            qz = self.quant_z.lookup(z_idx)
            if torch.is_grad_enabled():
                qz = v + (qz - v).detach()
            return qz.reshape(b, s, -1), z_idx.reshape(b, s, 1)
        if torch.is_grad_enabled():
            qz = v + (self.quant_z.lookup(z_idx) - v).detach()
            qz_prime = self.f_omega(qz)
            a_idx = self.quant_a.nearest(qz_prime)
            qa = qz_prime + (self.quant_a.lookup(a_idx) - qz_prime).detach()
        else:
            table_zp, table_a, table_qa = self._code_table()
            a_idx = table_a[z_idx] if with_codes else None
            qa = F.embedding(z_idx, table_qa)
            qz_prime = F.embedding(z_idx, table_zp) if self.spatial_input != "qa" else None
        emb = self._decoder_input(None, qz_prime, qa)
        codes = torch.stack([z_idx, a_idx], dim=1).reshape(b, s, 2) if with_codes else None
        return emb.reshape(b, s, -1), codes

    def encode(self, actions: Tensor, timestamps: Tensor | None = None) -> Tensor:
        return self.encode_with_codes(actions, timestamps, with_codes=False)[0]

    def decode(self, codes: Tensor) -> Tensor:
        c = self.config
        sizes = (c.n_sub_codes, c.n_codes) if c.hierarchical else (c.n_sub_codes,)
        check_codes(type(self).__name__, codes, self.n_levels, sizes)
        b, s, _ = codes.shape
        flat = codes.reshape(b * s, -1)
        if not c.hierarchical:
            dec_in = self.quant_z.lookup(flat[:, 0])
        else:
            qa = self.quant_a.lookup(flat[:, 1])
            qz_prime = self.f_omega(self.quant_z.lookup(flat[:, 0])) if self.spatial_input != "qa" else None
            dec_in = self._decoder_input(None, qz_prime, qa)
        return self.decoder(dec_in).reshape(b, s, c.action_dim)

    def flops_per_action(self, training: bool = False) -> int:
        """FLOPs per action, counted as 2 x multiply-adds of the matrix products.

        Counting rule (shared by all our VQ tokenizers): every linear layer costs ``in*out`` MACs per
        action, a nearest-code search ``D*K`` MACs; elementwise work, weight normalisation (per batch)
        and lookups are not counted. ``training=False`` is the :meth:`encode` path as it runs without
        autograd: encoder, ``f_psi`` and the level-1 search (``f_omega`` and the level-2 search run on
        the 64 sub-codes once per batch, not per action, so they are not counted).
        ``training=True`` is one training step: 3x (forward + backward) the MACs of every trainable
        layer (encoder, ``f_psi``, ``f_omega``, both decoders) plus the searches once (no gradient).
        """
        c = self.config
        search = c.latent_dim * c.n_sub_codes + (c.latent_dim * c.n_codes if c.hierarchical else 0)
        if not training:
            return 2 * (matmul_macs(self.encoder) + matmul_macs(self.f_psi) + c.latent_dim * c.n_sub_codes)
        trainable = matmul_macs(self.encoder) + matmul_macs(self.f_psi) + matmul_macs(self.decoder)
        if c.hierarchical:
            trainable += matmul_macs(self.f_omega)
        if c.temporal_reconstruction:
            trainable += matmul_macs(self.temporal_decoder)
        return 2 * (3 * trainable + search)
