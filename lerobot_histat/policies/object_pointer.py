"""Object pointer: the policy's head points at one object per group and reads that object's own features.

Why. With several alike objects (CubeToZone: three cubes, three zones) the action depends on the features of
the ONE object the task names (the gripper-to-cube offset of the named cube). An MLP head would have to learn
that selection by gating all its inputs on what the decoder inferred from the prompt, and it learns *when*
the expert acts long before *where*. The pointer makes the selection a softmax over a group's members
computed from the decoder state, and passes the picked member's own (normalised) input features to the head,
exactly (the argmax: any blend would pull a gripper offset towards another cube's).

What trains the pointer. The action loss alone does not teach it where to point, so training also asks the
pointer to name the objects the episode's task text names (``red_cube`` -> "put the **red cube** in the
..."): a cross-entropy at every query step, from a decoder state that can know the task only from the prompt.
It is a training signal only; at inference the pointer reads the prompt (the task text is never an input).

Where the pick comes from (``source``). ``"decoder"``: a linear map of the decoder state, which encodes the
trained (cube, zone) pairs, so on a held-out pair its zone pick tends to fall on a zone trained with that cube.
``"prompt"`` (:class:`PromptMemberScorer`): each member is scored by one network shared by the group, from that
member's own features in the prompt's frames (and the frame's robot state and action), max over the frames.
Weights shared across members make the pick about what the demonstration does with an object (closes on it,
lets go over it), whatever its colour, and the cube's and the zone's picks independent of each other
(evidence: docs/in_context.md).

A group is objects whose features have the same layout in ``observation.environment_state`` (feature names
differing only by the object's name: ``red_cube_pose_x`` / ``green_cube_pose_x``, ``tcp_to_red_cube_x`` /
``tcp_to_green_cube_x``). :func:`resolve_groups` turns the names into input indices once, from the dataset's
feature names; the indices are saved in the policy config, so a checkpoint needs no dataset to run.
"""

from __future__ import annotations

import re

import torch
from lerobot.utils.constants import OBS_ENV_STATE
from torch import Tensor, nn

__all__ = ["ObjectPointer", "ObjectPointerError", "PromptMemberScorer", "group_members", "resolve_groups",
           "task_labels", "POINTER_SOURCES"]

#: where the pointer's pick comes from (see the module docstring)
POINTER_SOURCES = ("decoder", "prompt")
# The pick's logits are computed by the caller (the entity pointer: from PromptMemory, policies/entity_tokens.py).
EXTERNAL_SOURCE = "external"


class ObjectPointerError(ValueError):
    """An object group that cannot be resolved from the feature names (the message names the fix)."""


def _features_of(obj: str, names: list[str]) -> dict[str, int]:
    """``{name with the object replaced by '{}': index}`` of every feature whose name mentions ``obj`` as a
    run of whole ``_``-separated parts (``red_cube`` matches ``red_cube_pose_x`` and ``tcp_to_red_cube_x``, not
    ``red_cubes_x``)."""
    found = {}
    for i, name in enumerate(names):
        padded = f"_{name}_"
        at = padded.find(f"_{obj}_")
        if at >= 0:
            found[(padded[:at + 1] + "{}" + padded[at + 1 + len(obj):])[1:-1]] = i
    return found


def group_members(group: str) -> list[str]:
    """``'red_cube,green_cube blue_cube'`` -> ``['red_cube', 'green_cube', 'blue_cube']``."""
    return [m for m in re.split(r"[,\s]+", group) if m]


def task_labels(groups: list[str], tasks: list[str]) -> Tensor:
    """``(B, n_groups)``: per task text, the index of the one member of each group it names (``red_cube`` as
    "red cube", whole words, any case), or -1 when it names none or several."""
    out = torch.full((len(tasks), len(groups)), -1, dtype=torch.long)
    for g, group in enumerate(groups):
        patterns = [re.compile(r"\b" + re.escape(m.replace("_", " ")) + r"\b", re.IGNORECASE)
                    for m in group_members(group)]
        for b, task in enumerate(tasks):
            hits = [k for k, p in enumerate(patterns) if p.search(task)]
            if len(hits) == 1:
                out[b, g] = hits[0]
    return out


def resolve_groups(groups: list[str], names: list[str] | None) -> list[list[list[int]]]:
    """``["red_cube,green_cube,blue_cube", ...]`` (members separated by commas or spaces) + the
    environment-state feature names -> per group, per member, the input indices of its features in one shared
    order."""
    if not names:
        raise ObjectPointerError(
            "--policy.object_pointer_groups needs the names of observation.environment_state's features (the "
            "dataset's meta/info.json 'names'); this dataset has none: record it with lerobot-histat-record, or "
            "leave --policy.object_pointer_groups empty")
    resolved = []
    for group in groups:
        members = group_members(group)
        if len(members) < 2:
            raise ObjectPointerError(f"object pointer group {group!r} has {len(members)} member(s); a group names "
                                     "two or more comma-separated objects, e.g. 'red_cube,green_cube,blue_cube'")
        layouts = {m: _features_of(m, names) for m in members}
        for m, layout in layouts.items():
            if not layout:
                raise ObjectPointerError(
                    f"object {m!r} (group {group!r}) matches no observation.environment_state feature; the names "
                    f"are {names}")
        first = layouts[members[0]]
        for m in members[1:]:
            if set(layouts[m]) != set(first):
                raise ObjectPointerError(
                    f"objects {members[0]!r} and {m!r} of group {group!r} do not have the same features "
                    f"({sorted(first)} vs {sorted(layouts[m])}); a group holds objects of one kind")
        order = sorted(first, key=first.get)
        resolved.append([[layouts[m][t] for t in order] for m in members])
    return resolved


class PromptMemberScorer(nn.Module):
    """A prompt ``{environment_state (G, M, F), context (G, M, C), is_pad (G, M)}`` -> per group, logits over
    its members ``(G, members)``: one MLP per group scores member ``m`` at prompt frame ``t`` from ``m``'s own
    features at ``t`` and the frame's context (robot state, action); a member's logit is its best frame's score.
    """

    def __init__(self, groups: list[list[list[int]]], context_dim: int, hidden: int = 64):
        super().__init__()
        for g, members in enumerate(groups):
            self.register_buffer(f"index_{g}", torch.tensor(members, dtype=torch.long), persistent=False)
        self.score = nn.ModuleList(
            nn.Sequential(nn.Linear(len(members[0]) + context_dim, hidden), nn.GELU(), nn.Linear(hidden, hidden),
                          nn.GELU(), nn.Linear(hidden, 1))
            for members in groups)

    def forward(self, env_state: Tensor, context: Tensor, is_pad: Tensor) -> list[Tensor]:
        out = []
        for g, score in enumerate(self.score):
            members = env_state[..., getattr(self, f"index_{g}")]  # (G, M, members, F_g)
            ctx = context[:, :, None].expand(-1, -1, members.shape[2], -1)
            s = score(torch.cat([members, ctx], dim=-1)).squeeze(-1)  # (G, M, members)
            out.append(s.masked_fill(is_pad[..., None], float("-inf")).amax(1))
        return out


def broadcast_logits(logits: Tensor, h: Tensor) -> Tensor:
    """Per-sample logits ``(B, members)`` over the leading dimensions of ``h (B, ..., D)``; logits already per
    step ``(B, ..., members)`` (an entity pointer that picks at every step) as they are."""
    if logits.ndim == h.ndim:
        return logits
    return logits.reshape(logits.shape[0], *[1] * (h.ndim - 2), -1).expand(*h.shape[:-1], -1)


class ObjectPointer(nn.Module):
    """``(h (..., D), x (..., F)) -> (..., D)``: ``h`` plus a residual fusion of ``h`` with, per group, the features
    in ``x`` of the member the pointer picks (the argmax of its softmax; gradients through the softmax).

    The fusion is an MLP with two hidden layers of ``2 D``, so with the head behind it there are three hidden
    layers between the picked features and the action: with one, a policy grasped as precisely but rarely
    finished the task (evidence: docs/in_context.md)."""

    def __init__(self, d_model: int, groups: list[list[list[int]]], source: str = "decoder", context_dim: int = 0):
        super().__init__()
        if source not in (*POINTER_SOURCES, EXTERNAL_SOURCE):
            raise ValueError(f"unknown object pointer source {source!r}; valid: {', '.join(POINTER_SOURCES)}")
        for g, members in enumerate(groups):
            self.register_buffer(f"index_{g}", torch.tensor(members, dtype=torch.long), persistent=False)
        self.source = source
        if source == "decoder":
            self.logits = nn.ModuleList(nn.Linear(d_model, len(members)) for members in groups)
        elif source == "prompt":
            self.scorer = PromptMemberScorer(groups, context_dim)
        extra, hidden = sum(len(members[0]) for members in groups), 2 * d_model
        self.fuse = nn.Sequential(nn.Linear(d_model + extra, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
                                  nn.Linear(hidden, d_model))
        # A residual branch that starts at zero: at initialisation the head sees the decoder state alone, as
        # without a pointer, and the picked features come in as they help.
        nn.init.zeros_(self.fuse[-1].weight)
        nn.init.zeros_(self.fuse[-1].bias)

    def group_logits(self, h: Tensor, prompt_logits: list[Tensor] | None = None) -> list[Tensor]:
        """Per group, the pointer's logits over its members ``(..., members)``: from the decoder states ``h``, or
        (source ``"prompt"``, ``"external"``) the given ones, per prompt ``(B, members)`` for every step of ``h``
        or per step."""
        if self.source == "decoder":
            return [head(h) for head in self.logits]
        if prompt_logits is None:
            raise ValueError(f"this object pointer picks from the prompt (source {self.source!r}): pass the "
                             "prompt's logits (ICRT.pointer_logits of the prompt each sample reads)")
        return [broadcast_logits(logits, h) for logits in prompt_logits]

    def prompt_logits(self, prompt: dict[str, Tensor], context_keys: list[str]) -> list[Tensor] | None:
        """Per group, logits ``(G, members)`` of a (normalised) prompt ``{environment_state, <context_keys>,
        is_pad}``; None for source ``"decoder"`` (its pick comes from the decoder state)."""
        if self.source != "prompt":
            return None
        context = torch.cat([prompt[k] for k in context_keys], dim=-1)
        return self.scorer(prompt[OBS_ENV_STATE], context, prompt["is_pad"])

    def weights(self, h: Tensor, prompt_logits: list[Tensor] | None = None) -> list[Tensor]:
        """Per group, the pointer's distribution over its members ``(..., members)``."""
        return [logits.softmax(-1) for logits in self.group_logits(h, prompt_logits)]

    def label_loss(self, h: Tensor, labels: Tensor, valid: Tensor, prompt_logits: list[Tensor] | None = None
                   ) -> tuple[Tensor, float]:
        """Cross-entropy of the pointer at decoder states ``h (B, N, D)`` against the task's members
        ``labels (B, n_groups)`` (-1: none), over the ``valid (B, N)`` steps; and the share pointed right."""
        losses, right, count = [], 0.0, 0
        for g, logits in enumerate(self.group_logits(h, prompt_logits)):
            target = labels[:, g, None].expand(-1, logits.shape[1])  # (B, N)
            keep = valid & (target >= 0)
            if keep.any():
                losses.append(nn.functional.cross_entropy(logits[keep], target[keep]))
                right += float((logits[keep].argmax(-1) == target[keep]).sum())
                count += int(keep.sum())
        if not losses:
            return h.new_zeros(()), float("nan")
        return torch.stack(losses).mean(), right / count

    def forward(self, h: Tensor, x: Tensor, prompt_logits: list[Tensor] | None = None) -> Tensor:
        picked = []
        for g, soft in enumerate(self.weights(h, prompt_logits)):
            # One member exactly (straight-through: the forward value is the argmax's one-hot, the gradient the
            # softmax's): a 0.95/0.05 blend would shift a gripper offset by 5% of the distance to another cube.
            w = nn.functional.one_hot(soft.argmax(-1), soft.shape[-1]).to(soft.dtype) + soft - soft.detach()
            members = x[..., getattr(self, f"index_{g}")]  # (..., members, features)
            picked.append((w[..., None] * members).sum(-2))
        return h + self.fuse(torch.cat([h, *picked], dim=-1))

    def picked(self, h: Tensor, x: Tensor, prompt_logits: list[Tensor] | None = None) -> list[Tensor]:
        """Per group, the picked member's features ``(..., features)`` (what :meth:`forward` fuses)."""
        out = []
        for g, w in enumerate(self.weights(h, prompt_logits)):
            members = x[..., getattr(self, f"index_{g}")]  # (..., members, features)
            at = w.argmax(-1)[..., None, None].expand(*members.shape[:-2], 1, members.shape[-1])
            out.append(members.gather(-2, at).squeeze(-2))
        return out
