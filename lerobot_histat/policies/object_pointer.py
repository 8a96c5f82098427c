"""Object pointer: the policy's head points at one object per group and reads that object's own features.

Why. In a scene with several alike objects (CubeToZone: three cubes, three zones) the action depends on the
features of the ONE object the task names: the gripper-to-cube offset of the named cube. An MLP head has to
build that selection by gating 48 inputs on what the decoder inferred from the prompt, and at CPU budgets it
learns *when* the expert acts long before *where*: told the pair, a single-step MLP on CubeToZone succeeds in
1/18 validation rollouts, given the named objects' features as extra inputs in 10/18
(``benchmarks/icl_learnability_probe.py``, ``results/icl/learnability_probe_named_history4.json``). The pointer
makes the selection a softmax over a group's members computed from the decoder state, and passes the picked
member's own (normalised) input features to the head, exactly (the argmax; a blend of 0.95 and 0.05 would move
a gripper offset by 5% of the distance to another cube, about the precision a grasp needs).

What trains the pointer. The action loss alone does not: on the oracle's data a pointer trained only through
it lifts the named cube but never sets it down in the named zone (0/18), because the MLP learns the task from
the state before any pick explains the actions better than another. So training also asks the pointer to name
the objects the episode's task text names (``red_cube`` -> "put the **red cube** in the ..."): a
cross-entropy at every query step, from a decoder state that can know the task only from the prompt. It is a
training signal only; at inference the pointer reads the prompt (the task text is never an input). Probe
results, validation seeds: ``results/icl/learnability_probe_pointer*_history4.json``.

A group is objects whose features have the same layout in ``observation.environment_state`` (feature names
differing only by the object's name: ``red_cube_pose_x`` / ``green_cube_pose_x``, ``tcp_to_red_cube_x`` /
``tcp_to_green_cube_x``). :func:`resolve_groups` turns the names into input indices once, from the dataset's
feature names; the indices are saved in the policy config, so a checkpoint needs no dataset to run.
"""

from __future__ import annotations

import re

import torch
from torch import Tensor, nn

__all__ = ["ObjectPointer", "ObjectPointerError", "group_members", "resolve_groups", "task_labels"]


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


class ObjectPointer(nn.Module):
    """``(h (..., D), x (..., F)) -> (..., D)``: ``h`` plus a residual fusion of ``h`` with, per group, the features
    in ``x`` of the member the pointer picks (the argmax of its softmax; gradients through the softmax).

    The fusion is an MLP with two hidden layers of ``2 D``, so with the head behind it there are three hidden
    layers between the picked features and the action: with one (the picked features concatenated in front of
    a one-layer head), the oracle probe grasped as precisely but succeeded in 0/18 validation rollouts, with
    three in 14/18 (``results/icl/learnability_probe_pointer_ce{_hard,_deep}_history4.json``)."""

    def __init__(self, d_model: int, groups: list[list[list[int]]]):
        super().__init__()
        for g, members in enumerate(groups):
            self.register_buffer(f"index_{g}", torch.tensor(members, dtype=torch.long), persistent=False)
        self.logits = nn.ModuleList(nn.Linear(d_model, len(members)) for members in groups)
        extra, hidden = sum(len(members[0]) for members in groups), 2 * d_model
        self.fuse = nn.Sequential(nn.Linear(d_model + extra, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
                                  nn.Linear(hidden, d_model))
        # A residual branch that starts at zero: at initialisation the head sees the decoder state alone, as
        # without a pointer, and the picked features come in as they help.
        nn.init.zeros_(self.fuse[-1].weight)
        nn.init.zeros_(self.fuse[-1].bias)

    def group_logits(self, h: Tensor) -> list[Tensor]:
        """Per group, the pointer's logits over its members ``(..., members)``."""
        return [head(h) for head in self.logits]

    def weights(self, h: Tensor) -> list[Tensor]:
        """Per group, the pointer's distribution over its members ``(..., members)``."""
        return [logits.softmax(-1) for logits in self.group_logits(h)]

    def label_loss(self, h: Tensor, labels: Tensor, valid: Tensor) -> tuple[Tensor, float]:
        """Cross-entropy of the pointer at decoder states ``h (B, N, D)`` against the task's members
        ``labels (B, n_groups)`` (-1: none), over the ``valid (B, N)`` steps; and the share pointed right."""
        losses, right, count = [], 0.0, 0
        for g, logits in enumerate(self.group_logits(h)):
            target = labels[:, g, None].expand(-1, logits.shape[1])  # (B, N)
            keep = valid & (target >= 0)
            if keep.any():
                losses.append(nn.functional.cross_entropy(logits[keep], target[keep]))
                right += float((logits[keep].argmax(-1) == target[keep]).sum())
                count += int(keep.sum())
        if not losses:
            return h.new_zeros(()), float("nan")
        return torch.stack(losses).mean(), right / count

    def forward(self, h: Tensor, x: Tensor) -> Tensor:
        picked = []
        for g, soft in enumerate(self.weights(h)):
            # One member exactly (straight-through: the forward value is the argmax's one-hot, the gradient the
            # softmax's): a 0.95/0.05 blend would shift a gripper offset by 5% of the distance to another cube.
            w = nn.functional.one_hot(soft.argmax(-1), soft.shape[-1]).to(soft.dtype) + soft - soft.detach()
            members = x[..., getattr(self, f"index_{g}")]  # (..., members, features)
            picked.append((w[..., None] * members).sum(-2))
        return h + self.fuse(torch.cat([h, *picked], dim=-1))

    def picked(self, h: Tensor, x: Tensor) -> list[Tensor]:
        """Per group, the picked member's features ``(..., features)`` (what :meth:`forward` fuses)."""
        out = []
        for g, w in enumerate(self.weights(h)):
            members = x[..., getattr(self, f"index_{g}")]  # (..., members, features)
            at = w.argmax(-1)[..., None, None].expand(*members.shape[:-2], 1, members.shape[-1])
            out.append(members.gather(-2, at).squeeze(-2))
        return out
