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
``timestamp_mode="chunk"`` uses ``i / (S - 1)`` when no timestamps are passed, ``i`` being the
position in the sequence handed over and ``S`` its length (there is no tokenizer ``seq_len``: the
paper's S is the policy's chunk length, see :mod:`~lerobot_histat.tokenizers.base`).

Structure: the pipeline (encoder -> ``f_psi`` -> quantize -> spatial decoder, losses, metrics, FLOP
rule) is :class:`~lerobot_histat.tokenizers.autoencoder.QuantizedAutoencoder`; this module composes
its quantize stage from two :class:`~lerobot_histat.tokenizers.quantize.VectorQuantizer` levels (each
weighted by lambda_vq) and ``f_omega``, and adds the
:class:`~lerobot_histat.tokenizers.temporal.TemporalDecoder` (lambda_temp); ``f_psi`` and ``f_omega``
carry lambda_reg.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch
from torch import Tensor
from torch.nn import functional as F

from lerobot_histat.tokenizers.base import register_tokenizer, TokenizerInputError
from lerobot_histat.tokenizers.autoencoder import CodebookConfig, Quantized, QuantizedAutoencoder
from lerobot_histat.tokenizers.layers import chunk_positions
from lerobot_histat.tokenizers.lipschitz import LIPSCHITZ_MODES, LipschitzMLP
from lerobot_histat.tokenizers.losses import LossBook
from lerobot_histat.tokenizers.quantize import VectorQuantizer
from lerobot_histat.tokenizers.temporal import TemporalDecoder

logger = logging.getLogger(__name__)

TEMPORAL_INPUTS = ("qz", "qz_prime", "qa")
SPATIAL_INPUTS = ("qa", "qz_prime", "both")
TIMESTAMP_MODES = ("episode", "chunk")


@dataclass
class HiSTATConfig(CodebookConfig):
    """HiST-AT settings; defaults follow the paper's Section IV-A (see the module docstring)."""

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

    def __post_init__(self) -> None:
        super().__post_init__()
        for name, value, allowed in (
            ("temporal_input", self.temporal_input, TEMPORAL_INPUTS),
            ("spatial_input", self.spatial_input, SPATIAL_INPUTS),
            ("timestamp_mode", self.timestamp_mode, TIMESTAMP_MODES),
            ("lipschitz_mode", self.lipschitz_mode, LIPSCHITZ_MODES),
        ):
            if value not in allowed:
                raise ValueError(f"HiSTATConfig.{name}={value!r} is not one of {allowed}")
        if self.omega_depth < 1:
            raise ValueError(f"HiSTATConfig.omega_depth must be >= 1, got {self.omega_depth}")


@register_tokenizer("histat")
class HiSTATTokenizer(QuantizedAutoencoder):
    config_class = HiSTATConfig
    config: HiSTATConfig

    def _build_latent(self) -> None:
        c = self.config
        self.f_psi = LipschitzMLP([c.encoder_dims[-1], c.latent_dim], final_activation="sigmoid",
                                  mode=c.lipschitz_mode, reg_weight=c.lambda_reg)
        vq_kwargs = dict(commit_weight=c.lambda_vq, codebook_weight=c.lambda_vq, **c.codebook_kwargs())
        self.quant_z = VectorQuantizer(c.latent_dim, c.n_sub_codes, **vq_kwargs)
        if c.hierarchical:
            self.f_omega = LipschitzMLP([c.latent_dim] * (c.omega_depth + 1), hidden_activation="relu",
                                        mode=c.lipschitz_mode, reg_weight=c.lambda_reg)
            self.quant_a = VectorQuantizer(c.latent_dim, c.n_codes, **vq_kwargs)
        # One level: both decoders read Q^Z (the ablation switches do not apply).
        self.spatial_input = c.spatial_input if c.hierarchical else "qz"
        self.temporal_input = c.temporal_input if c.hierarchical else "qz"

    def _build_heads(self) -> None:
        c = self.config
        if c.temporal_reconstruction:
            self.temporal_decoder = TemporalDecoder(c.latent_dim, c.temporal_hidden_dim, c.lambda_temp)

    # -- what the pipeline asks -----------------------------------------------------------------------
    @property
    def project(self) -> LipschitzMLP:
        return self.f_psi

    @property
    def quantizers(self) -> list[VectorQuantizer]:
        return [self.quant_z, self.quant_a] if self.config.hierarchical else [self.quant_z]

    @property
    def regularised(self) -> dict[str, LipschitzMLP]:
        return {"_z": self.f_psi, "_a": self.f_omega} if self.config.hierarchical else {"_z": self.f_psi}

    @property
    def recon_weight(self) -> float:
        return self.config.lambda_spat

    @property
    def embedding_dim(self) -> int:
        return 2 * self.config.latent_dim if self.spatial_input == "both" else self.config.latent_dim

    # -- the hierarchy --------------------------------------------------------------------------------
    def _decoder_input(self, parts: dict[str, Tensor]) -> Tensor:
        if self.spatial_input == "both":
            return torch.cat([parts["qz_prime"], parts["qa"]], dim=-1)
        return parts[self.spatial_input]

    def quantize(self, latents: Tensor, weights: Tensor | None, book: LossBook) -> Quantized:
        out_z = self.quant_z(latents, weights)
        book.add(out_z, "_z")
        parts = {"qz": out_z.quantized}
        if not self.config.hierarchical:
            return Quantized(out_z.quantized, out_z.indices[:, None], parts)
        parts["qz_prime"] = self.f_omega(parts["qz"])
        out_a = self.quant_a(parts["qz_prime"], weights)
        book.add(out_a, "_a")
        parts["qa"] = out_a.quantized
        codes = torch.stack([out_z.indices, out_a.indices], dim=1)
        return Quantized(self._decoder_input(parts), codes, parts)

    def add_head_losses(self, z: Quantized, timestamps: Tensor | None, batch_shape: tuple[int, int],
                        weights: Tensor | None, book: LossBook) -> None:
        if self.config.temporal_reconstruction:
            t_in = z.parts[self.temporal_input]
            book.add(self.temporal_decoder.loss(t_in, self._targets(timestamps, *batch_shape, t_in), weights))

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

    def _code_table(self) -> tuple[Tensor, Tensor, Tensor]:
        """``f_omega`` and the level-2 assignment depend only on which of the ``n_sub_codes`` codes was
        chosen, so they can be evaluated once per sub-code: returns ``Q^Z'`` of every sub-code
        ``(n_sub, D)``, its level-2 index ``(n_sub,)`` and ``Q^A`` ``(n_sub, D)``."""
        qz_prime = self.f_omega(self.quant_z.codebook)
        a_idx = self.quant_a.nearest(qz_prime)
        return qz_prime, a_idx, self.quant_a.lookup(a_idx)

    def _encode_rows(self, latents: Tensor, with_codes: bool) -> tuple[Tensor, Tensor | None]:
        """Without autograd (inference) the hierarchy is evaluated through the per-sub-code table of
        :meth:`_code_table` (exact: same codes and embeddings, but ``f_omega`` runs on 64 codebook rows
        instead of every action). With autograd on it runs the straight-through path of ``forward``."""
        if not self.config.hierarchical:
            qz, z_idx = self.quant_z.quantize(latents)
            return qz, z_idx[:, None]
        if torch.is_grad_enabled():
            qz, z_idx = self.quant_z.quantize(latents)
            qz_prime = self.f_omega(qz)
            qa, a_idx = self.quant_a.quantize(qz_prime)
            parts = {"qz": qz, "qz_prime": qz_prime, "qa": qa}
        else:
            z_idx = self.quant_z.nearest(latents)
            table_zp, table_a, table_qa = self._code_table()
            a_idx = table_a[z_idx] if with_codes else None
            parts = {"qa": F.embedding(z_idx, table_qa)}
            if self.spatial_input != "qa":
                parts["qz_prime"] = F.embedding(z_idx, table_zp)
        codes = torch.stack([z_idx, a_idx], dim=1) if with_codes else None
        return self._decoder_input(parts), codes

    def _decoder_input_from_codes(self, codes: Tensor) -> Tensor:
        """``Q^A = A[a_index]``; ``Q^Z' = f_omega(Z[z_index])`` where the decoder reads it."""
        if not self.config.hierarchical:
            return self.quant_z.lookup(codes[:, 0])
        parts = {"qa": self.quant_a.lookup(codes[:, 1])}
        if self.spatial_input != "qa":
            parts["qz_prime"] = self.f_omega(self.quant_z.lookup(codes[:, 0]))
        return self._decoder_input(parts)
