"""An ``icrt_histat`` rollout: what ``select_action`` keeps between calls, and the stateless chunk prediction.

The model sees in a rollout what it saw in training: the prompt, then at most the last ``n_query_steps``
(observation, executed action) steps (:class:`~lerobot_histat.policies.transformer.RolloutContext` keeps that
window in the decoder's cache). A new chunk is predicted every ``n_action_steps`` steps; in between, the
observations and executed actions wait in :class:`ICRTRollout` and enter the context together, so the
decoder runs once per chunk. Chunk tokenizers (FAST) embed the step's action with the ``L - 1`` executed
actions before it, which the rollout keeps as well.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Any, NamedTuple

import torch
from torch import Tensor

from lerobot_histat.policies.transformer import RolloutContext

ACTION = "action"


class PromptReadout(NamedTuple):
    """What a query reads from its prompt besides the decoder's cache, one row per prompt (None: the policy has
    no such part)."""

    pointer_logits: list[Tensor] | None = None  # the object pointer's per-group logits (G, members)
    memory: Tensor | None = None  # (G, slots, D): per observation slot, what the prompt did with it

    def select(self, rows: Tensor) -> PromptReadout:
        """The rows ``rows`` (one per query sample)."""
        return PromptReadout(None if self.pointer_logits is None else [p[rows] for p in self.pointer_logits],
                             None if self.memory is None else self.memory[rows])


# (batch size, device) -> prompt tokens, their validity, and the prompts' readout
PromptTokens = Callable[[int, torch.device], tuple[Tensor, Tensor, PromptReadout]]


def interleave(*parts: Tensor) -> Tensor:
    """Per-step tokens, each ``(B, T, D)`` or ``(B, T, k, D)``, -> one sequence ``(B, T * sum(k), D)``, step by
    step: ``interleave(obs, act)`` gives ``o1, a1, o2, a2, ...`` (an observation of several tokens keeps them
    together: ``o1_1 .. o1_K, a1, o2_1, ...``)."""
    parts = [p if p.ndim == 4 else p.unsqueeze(2) for p in parts]
    x = torch.cat(parts, dim=2)
    B, T, S, D = x.shape
    return x.reshape(B, T * S, D)


class ChunkEnsembler:
    """Temporal ensembling of overlapping action chunks (ACT, Zhao et al. 2023, Alg. 2), also when a new chunk
    comes only every few steps.

    The action executed at step t is the weighted mean of every stored chunk's prediction for t, with weights
    ``exp(-coeff * k)``, ``k = 0`` for the oldest of those chunks: ``coeff < 0`` favours newer chunks (ICRT),
    ``coeff = 0.01`` is ACT's default. With a chunk every step this is LeRobot's ``ACTTemporalEnsembler``
    (tested); with a chunk every ``n_action_steps`` steps the steps in between cost no network call.
    """

    def __init__(self, coeff: float, chunk_size: int):
        self.coeff, self.chunk_size = coeff, chunk_size
        self.reset()

    def reset(self) -> None:
        self.step = 0
        self.chunks: deque[tuple[int, Tensor]] = deque()  # (first step it predicts, chunk (B, C, A))

    def add(self, chunk: Tensor) -> None:
        """A chunk predicted now: actions for steps ``step .. step + chunk_size - 1``."""
        self.chunks.append((self.step, chunk))
        while self.chunks[0][0] + self.chunk_size <= self.step:
            self.chunks.popleft()

    def next_action(self) -> Tensor:
        """The ensembled action of the current step (then the step advances)."""
        preds = [c[:, self.step - s] for s, c in self.chunks if s + self.chunk_size > self.step]
        if not preds:
            raise RuntimeError("no stored chunk covers this step: n_action_steps must not exceed chunk_size")
        w = torch.exp(-self.coeff * torch.arange(len(preds), dtype=preds[0].dtype, device=preds[0].device))
        self.step += 1
        return torch.einsum("k,kba->ba", w / w.sum(), torch.stack(preds))


class ICRTRollout:
    """``select_action``'s state between calls, for a batch of environments; ``reset()`` starts a new rollout."""

    def __init__(self, config):
        self.config = config
        self.reset()

    def reset(self) -> None:
        self.context: RolloutContext | None = None
        # Steps not yet in the context: observations since the last decoder call and the actions executed
        # between them.
        self._pending_obs: list[dict[str, Tensor]] = []
        self._pending_actions: list[Tensor] = []
        self._action_history: Tensor | None = None  # last L-1 executed actions (chunk tokenizers)
        self._queue: deque = deque(maxlen=self.config.n_action_steps)
        coeff = self.config.temporal_ensemble_coeff
        self._ensembler = ChunkEnsembler(coeff, self.config.chunk_size) if coeff is not None else None
        self._steps = 0
        self._readout = PromptReadout()  # what this rollout's prompts give besides their tokens

    def step(self, model, obs: dict[str, Tensor], prompt_tokens: PromptTokens) -> Tensor:
        """The normalised action ``(B, A)`` for the observation ``obs`` (``(B, ...)`` per key)."""
        B = next(iter(obs.values())).shape[0]
        if self.context is None:
            self.context = RolloutContext(model.decoder, self.config.n_query_steps, model.tokens_per_step)
            p_x, p_valid, self._readout = prompt_tokens(B, next(iter(obs.values())).device)
            self.context.start(p_x, p_valid)
        elif self.context.batch_size != B:
            raise ValueError(f"batch size changed from {self.context.batch_size} to {B} mid-rollout; call reset()")
        self._pending_obs.append(obs)
        if self._steps % self.config.n_action_steps == 0:  # a new chunk every n_action_steps steps
            chunk = model.chunks(self._flush(model)[:, -1], obs, self._readout)
            if self._ensembler is not None:
                self._ensembler.add(chunk)
            else:
                self._queue.clear()
                self._queue.extend(chunk[:, : self.config.n_action_steps].transpose(0, 1))
        action = self._ensembler.next_action() if self._ensembler is not None else self._queue.popleft()
        self._steps += 1
        self._pending_actions.append(action)
        return action

    def _flush(self, model) -> Tensor:
        """Append the pending ``[a_s, o_s+1, ..., a_t-1, o_t]`` to the context; their decoder outputs."""
        obs = {k: torch.stack([o[k] for o in self._pending_obs], dim=1) for k in self._pending_obs[0]}
        tokens = model.observation_tokens(obs, memory=self._readout.memory)  # (B, T, K, D)
        if not self._pending_actions:
            tokens = tokens.flatten(1, 2)
        else:
            acts = torch.stack(self._pending_actions, dim=1)
            L = model.chunk_len
            hist = self._action_history if self._action_history is not None else acts[:, :1].expand(-1, L - 1, -1)
            seq = torch.cat([hist, acts], dim=1)
            a_tok, _ = model.action_tokens(seq, acts.shape[1], with_losses=False)
            tokens = interleave(a_tok, tokens)
            self._action_history = seq[:, seq.shape[1] - (L - 1):]
        self._pending_obs, self._pending_actions = [], []
        return self.context.append(tokens)


def predict_chunk(model, config, obs: dict[str, Tensor], batch: dict[str, Any], windowed: bool,
                  prompt_tokens: PromptTokens) -> Tensor:
    """Stateless: the normalised chunk ``(B, chunk_size, A)`` for the LAST observation of ``obs`` (one step
    ``(B, ...)``, or a window ``(B, T, ...)`` with the actions executed between its steps in
    ``batch["action"] (B, T-1, A)``); at most the last ``n_query_steps`` steps are used, as in training."""
    if not windowed:
        obs = {k: v[:, None] for k, v in obs.items()}
    T = next(iter(obs.values())).shape[1]
    keep = min(T, config.n_query_steps)
    B = next(iter(obs.values())).shape[0]
    p_x, p_valid, readout = prompt_tokens(B, next(iter(obs.values())).device)
    o_tok = model.observation_tokens({k: v[:, T - keep:] for k, v in obs.items()}, memory=readout.memory)
    if keep > 1:
        a_tok, _ = model.action_tokens(model.with_history(batch[ACTION][:, -(keep - 1):]), keep - 1, with_losses=False)
        query = torch.cat([interleave(o_tok[:, :-1], a_tok), o_tok[:, -1]], dim=1)
    else:
        query = o_tok[:, -1]
    valid = torch.ones(query.shape[:2], dtype=torch.bool, device=query.device)
    return model.chunks(model(query, valid, p_x, p_valid)[:, -1], {k: v[:, -1] for k, v in obs.items()}, readout)
