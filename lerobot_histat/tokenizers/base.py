"""The one interface every action tokenizer implements.

A policy holds an :class:`ActionTokenizer` without knowing which one it is. It hands over a batch of
action sequences ``(B, S, action_dim)`` (already normalised by the policy's pre-processor) and their
normalised timestamps ``(B, S)`` in [0, 1], and gets back a :class:`TokenizerOutput`:

- ``embeddings`` ``(B, S, embedding_dim)``: one vector per action, what the policy projects into its
  transformer width (for VQ tokenizers: the quantised latent the decoder reads);
- ``codes`` ``(B, S, n_levels)`` long, or ``None`` for continuous tokenizers (MLP);
- ``reconstruction`` ``(B, S, action_dim)``: the decoded actions;
- ``losses``: named, *unweighted*, differentiable loss terms;
- ``loss``: their weighted total (what the policy adds to its own loss);
- ``metrics``: floats for logging (code usage, perplexity, ...).

Tokenizer configs are draccus choices, so ``--policy.tokenizer.type=histat|lipvq|vq|lfq|fast|bin|mlp``
selects one on the LeRobot command line. All learned and fitted state lives in the module's
``state_dict`` (parameters and buffers), so it is saved in the policy's safetensors file.

Sequence length. The paper's ``S`` (IV-A: S = 16 on RoboCasa, S = 30 on ManiSkill) is the length of
the action chunks in its ``(B*S) x D`` batches, and HiST-AT, LipVQ-VAE, VQ-VAE, LFQ-VAE, MLP and binning
encode every row of that matrix on its own (eq. 3 and after work per action). So ``S`` is not a
tokenizer setting: it is whatever length the *policy* hands over (ICRT's windows, ACT's
``--policy.chunk_size``), and the config has no ``seq_len`` for these tokenizers. Only a tokenizer that
really reads whole chunks has one: FAST's ``seq_len`` is its DCT chunk length, and its ``min_seq_len``.
HiST-AT's ``timestamp_mode="chunk"`` uses each action's position in the sequence it is given.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import ClassVar

import draccus
import torch
from torch import Tensor, nn


@dataclass
class TokenizerConfig(draccus.ChoiceRegistry, abc.ABC):
    """Fields every tokenizer shares. ``action_dim`` is filled in by the policy from the dataset."""

    action_dim: int = 7

    #: True for tokenizers whose embeddings only the policy loss can train (their own loss, if any,
    #: trains at most a probe decoder): ICRT's MLP encoder, binning, FAST. The policy never detaches them.
    trained_by_policy: ClassVar[bool] = False

    @property
    def type(self) -> str:
        return self.get_choice_name(self.__class__)

    @property
    def min_seq_len(self) -> int:
        """Shortest action sequence the tokenizer accepts: 1 for per-action tokenizers, the chunk length
        for tokenizers that embed whole chunks (FAST). Read by policies without building the tokenizer."""
        return 1


@dataclass
class TokenizerOutput:
    embeddings: Tensor
    reconstruction: Tensor
    loss: Tensor
    losses: dict[str, Tensor] = field(default_factory=dict)
    metrics: dict[str, float] = field(default_factory=dict)
    codes: Tensor | None = None


class TokenizerInputError(ValueError):
    """Raised for action batches a tokenizer cannot take; the message names the problem and the fix."""


class ActionTokenizer(nn.Module, abc.ABC):
    """Base class. Subclasses set ``config_class`` and implement ``forward``/``encode``/``decode``."""

    config_class: type[TokenizerConfig]
    # Tokenizers with dataset-fitted state (binning, FAST) set this and implement ``fit``.
    requires_fit: bool = False

    def __init__(self, config: TokenizerConfig):
        super().__init__()
        self.config = config

    @property
    def min_seq_len(self) -> int:
        """Shortest sequence the tokenizer accepts; the config says it (one source for both)."""
        return self.config.min_seq_len

    # -- what the policy needs to know -------------------------------------------------------------
    @property
    @abc.abstractmethod
    def embedding_dim(self) -> int:
        """Size of the per-action embedding returned in ``TokenizerOutput.embeddings``."""

    @property
    def is_fitted(self) -> bool:
        return True

    def fit(self, actions: Tensor, episode_index: Tensor | None = None) -> None:
        """Fit dataset-dependent state from training actions ``(N, action_dim)`` (normalised as the
        policy sees them; ``episode_index`` ``(N,)`` lets chunked tokenizers keep chunks inside one
        episode). No-op for tokenizers that learn everything by gradient descent."""

    def flops_per_action(self, training: bool = False) -> int:
        """FLOPs per action (2 x multiply-adds) of ``encode`` (``training=False``) or of one training
        step (forward + backward + update). Used by ``benchmarks/tokenizer_speed.py``."""
        raise NotImplementedError

    # -- the three operations -----------------------------------------------------------------------
    @abc.abstractmethod
    def forward(self, actions: Tensor, timestamps: Tensor | None = None,
                action_is_pad: Tensor | None = None) -> TokenizerOutput:
        """Training/inference pass: embeddings, codes, reconstruction and losses."""

    def encode(self, actions: Tensor, timestamps: Tensor | None = None) -> Tensor:
        """Per-action embeddings ``(B, S, embedding_dim)`` only (no loss bookkeeping)."""
        return self.forward(actions, timestamps).embeddings

    @abc.abstractmethod
    def decode(self, codes_or_embeddings: Tensor) -> Tensor:
        """Actions ``(B, S, action_dim)`` from what ``forward`` returned as ``codes`` (discrete
        tokenizers) or ``embeddings`` (continuous ones)."""

    # -- input checks shared by all tokenizers ------------------------------------------------------
    def check_actions(self, actions: Tensor, timestamps: Tensor | None = None) -> None:
        name = type(self).__name__
        if not isinstance(actions, Tensor):
            raise TokenizerInputError(f"{name}: actions must be a torch.Tensor, got {type(actions).__name__}")
        if actions.ndim != 3:
            raise TokenizerInputError(
                f"{name}: actions must have shape (batch, seq_len, action_dim), got {tuple(actions.shape)}; "
                "add a batch or sequence dimension with actions[None] / actions[:, None]."
            )
        if actions.shape[-1] != self.config.action_dim:
            raise TokenizerInputError(
                f"{name}: action dimension is {actions.shape[-1]} but the tokenizer was built for "
                f"action_dim={self.config.action_dim}; set --policy.tokenizer.action_dim (the policy sets it "
                "from the dataset's 'action' feature) or pass actions of the right size."
            )
        if actions.shape[1] < self.min_seq_len:
            raise TokenizerInputError(
                f"{name}: sequence length {actions.shape[1]} is shorter than the {self.min_seq_len} actions "
                "this tokenizer needs; pad the sequence or lower the tokenizer's chunk length."
            )
        if not torch.isfinite(actions).all():
            bad = (~torch.isfinite(actions)).nonzero()[0].tolist()
            raise TokenizerInputError(
                f"{name}: actions contain NaN or inf (first at index {bad}); clean the dataset or check the "
                "normalisation statistics (a zero std gives inf)."
            )
        if timestamps is not None and timestamps.shape != actions.shape[:2]:
            raise TokenizerInputError(
                f"{name}: timestamps must have shape {tuple(actions.shape[:2])} (batch, seq_len), "
                f"got {tuple(timestamps.shape)}"
            )
        if self.requires_fit and not self.is_fitted:
            raise TokenizerInputError(
                f"{name}: used before fitting; call tokenizer.fit(actions) on training actions first "
                "(the policy does this from its dataset when it is created)."
            )


def check_codes(name: str, codes: Tensor, n_levels: int, sizes: tuple[int, ...]) -> None:
    """Validate a ``(B, S, n_levels)`` long code tensor before decoding it (``sizes``: codes per level)."""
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


#: tokenizer name -> its module class (filled by :func:`register_tokenizer` as each module is imported)
REGISTRY: dict[str, type[ActionTokenizer]] = {}


def register_tokenizer(name: str):
    """Class decorator: registers the tokenizer class and its config as the draccus choice ``name``."""

    def wrap(cls: type[ActionTokenizer]) -> type[ActionTokenizer]:
        TokenizerConfig.register_subclass(name)(cls.config_class)
        REGISTRY[name] = cls
        return cls

    return wrap


def make_tokenizer(config: TokenizerConfig) -> ActionTokenizer:
    """Build the tokenizer a config names. Tokenizer modules register themselves in ``REGISTRY``."""
    try:
        cls = REGISTRY[config.type]
    except KeyError as e:
        raise ValueError(f"unknown tokenizer type {config.type!r}; known: {sorted(REGISTRY)}") from e
    return cls(config)
