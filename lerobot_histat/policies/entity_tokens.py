"""Observation tokens: each step's observation as a small set of tokens, one per entity of the state (and one
per cell of each camera's feature map), so that the policy's attention can match what a prompt does with an
object to the same object now.

Why a set and not one vector. With several alike objects (three cubes) the action depends on the ONE object
the prompt acts on. An MLP over the whole state vector must learn to gate out the others' features, and at a
small budget it learns *when* the expert acts, not *where*. With one token per object, built by weights that
all objects of a kind share plus an embedding of each object's identity, "the gripper closed on the object
with identity i in the prompt" and "object i now" meet in attention, whatever i is, so a pairing never trained
is read the same way (Duan et al. 2017, VIMA; ACT reads an image feature map as tokens the same way).

Where the entities come from: :func:`find_entities`, one rule over the dataset's feature names that needs
no declaration per env (below). A checkpoint stores the resolved layout in its config, and a dataset whose
names differ from it is refused (:func:`check_feature_names`).
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from lerobot_histat.policies.observation_encoder import ObservationInputs
from lerobot_histat.policies.vision_trunks import encode_distinct_frames, feature_map

logger = logging.getLogger(__name__)

__all__ = ["Entity", "EntityLayout", "EntityTokenEncoder", "FeatureNamesMismatchError", "PromptMemory", "StepPointerScore", "alike_groups",
           "check_feature_names", "find_entities", "ENTITY_RULES"]

#: how :func:`find_entities` split a vector: entities from names, fixed-size chunks, or the whole vector
ENTITY_RULES = ("entities", "chunks", "single")
# A generated name carries no meaning: 'env_state_0', 'state_12', '3'.
_GENERIC = re.compile(r"^(.*_)?\d+$")


class FeatureNamesMismatchError(ValueError):
    """A dataset's feature names (or their order) differ from the ones a checkpoint was trained on."""


@dataclass(frozen=True)
class Entity:
    name: str  # e.g. 'red' (the word the repeated names differ by), or a block's name
    kind: str  # entities of one kind share an encoder, e.g. '{}_cube_pose + tcp_to_{}_cube'
    index: tuple[int, ...]  # input indices of its features, in the kind's order


@dataclass(frozen=True)
class EntityLayout:
    rule: str  # one of ENTITY_RULES
    entities: tuple[Entity, ...]

    def to_config(self) -> dict:
        return {"rule": self.rule, "entities": [[e.name, e.kind, list(e.index)] for e in self.entities]}

    @classmethod
    def from_config(cls, d: dict) -> EntityLayout:
        return cls(d["rule"], tuple(Entity(n, k, tuple(int(i) for i in idx)) for n, k, idx in d["entities"]))

    @property
    def kinds(self) -> list[str]:
        return list(dict.fromkeys(e.kind for e in self.entities))

    def describe(self) -> str:
        if self.rule != "entities":
            return f"{self.rule}: {len(self.entities)} token(s) of {[len(e.index) for e in self.entities]} features"
        by_kind = {k: [e.name for e in self.entities if e.kind == k] for k in self.kinds}
        return "entities: " + "; ".join(f"{k} x {len(v)} ({', '.join(v)})" for k, v in by_kind.items())


def _chunks(n: int, size: int, rule: str) -> EntityLayout:
    return EntityLayout(rule, tuple(Entity(f"chunk_{j}", f"chunk{min(size, n - j * size)}",
                                           tuple(range(j * size, min(n, (j + 1) * size))))
                                    for j in range((n + size - 1) // size)))


def find_entities(names: list[str] | None, dim: int, chunk_size: int = 8) -> EntityLayout:
    """Split a state vector of ``dim`` features into entities by its feature ``names``.

    The rule, for any LeRobotDataset's ``names``:

    1. A feature's *block* is its name without the last ``_`` word (the axis: ``red_cube_pose_qw`` ->
       ``red_cube_pose``); the block's *layout* is its axes in order.
    2. Blocks of one layout whose names differ in exactly one word form a *repeated layout* with a template:
       ``{}_cube_pose`` over ``red, green, blue``; ``tcp_to_{}_cube`` over the same three.
    3. Templates over the same set of words are one *kind*; each word is an *entity* of that kind, holding the
       features of all its templates (``red`` = ``red_cube_pose`` + ``tcp_to_red_cube``). Entities of a kind
       share one encoder.
    4. A block in no repeated layout is an entity of its own kind (PickCube: ``cube_pose``, ``goal_pos``).

    Without usable names (none, generated ones like ``env_state_3``, duplicates, or a length other than
    ``dim``) the vector is cut into chunks of ``chunk_size`` features (rule ``"chunks"``); a vector of at most
    ``chunk_size`` features, or names that give one block, stay one token (``"single"``).
    """
    if dim <= 0:
        raise ValueError(f"a state vector has at least one feature, got dim={dim}")
    usable = (names is not None and len(names) == dim and len(set(names)) == dim
              and not all(_GENERIC.match(str(n)) for n in names))
    if not usable:
        return _chunks(dim, chunk_size, "single" if dim <= chunk_size else "chunks")
    blocks: dict[str, list[tuple[str, int]]] = {}
    for i, name in enumerate(names):
        words = str(name).split("_")
        block, axis = ("_".join(words[:-1]), words[-1]) if len(words) > 1 else (str(name), "")
        blocks.setdefault(block, []).append((axis, i))
    if len(blocks) == 1:
        return EntityLayout("single", (Entity(next(iter(blocks)), "state", tuple(range(dim))),))
    layout = {b: tuple(a for a, _ in feats) for b, feats in blocks.items()}
    # Repeated layouts: (template, layout) -> {word: block}
    templates: dict[tuple[str, tuple], dict[str, str]] = {}
    for b in blocks:
        words = b.split("_")
        for p in range(len(words)):
            key = ("_".join(words[:p] + ["{}"] + words[p + 1:]), layout[b])
            templates.setdefault(key, {})[words[p]] = b
    # Each block joins its largest repeated layout (ties: the earlier word position, then the template name).
    best: dict[str, tuple[str, tuple]] = {}
    for key, members in sorted(templates.items(), key=lambda kv: (-len(kv[1]), kv[0][0])):
        if len(members) < 2:
            continue
        if any(b in best for b in members.values()):
            continue  # a template only counts whole: every member must still be free
        for b in members.values():
            best[b] = key
    kinds: dict[frozenset, list[tuple[str, tuple]]] = {}
    for key in dict.fromkeys(best[b] for b in blocks if b in best):
        kinds.setdefault(frozenset(templates[key]), []).append(key)
    entities: list[Entity] = []
    for words, keys in kinds.items():
        kind = " + ".join(k[0] for k in keys)
        for w in words:
            index = tuple(i for k in keys for _, i in blocks[templates[k][w]])
            entities.append(Entity(w, kind, index))
    entities += [Entity(b, b, tuple(i for _, i in feats)) for b, feats in blocks.items() if b not in best]
    entities.sort(key=lambda e: min(e.index))  # the order the vector first mentions them: stable identities
    layout_out = EntityLayout("entities", tuple(entities))
    covered = sorted(i for e in entities for i in e.index)
    if covered != list(range(dim)):  # cannot happen by construction; a wrong split must never pass silently
        raise AssertionError(f"entity split of {names} covers {covered}")
    return layout_out


def alike_groups(layout: EntityLayout) -> list[list[int]]:
    """Per kind of two or more entities (the cubes, the zones), the positions of its entities in the layout:
    the groups an entity pointer picks one member of (nothing declared: they come from :func:`find_entities`)."""
    return [g for g in ([j for j, e in enumerate(layout.entities) if e.kind == k] for k in layout.kinds)
            if len(g) >= 2]


def check_feature_names(expected: dict[str, list[str] | None], got: dict[str, list[str] | None], where: str) -> None:
    """Refuse a dataset whose features' names or their order differ from the checkpoint's (``expected``):
    a reordered ``environment_state`` would otherwise be read as the wrong objects."""
    for key, want in expected.items():
        have = got.get(key)
        if want is None or have is None:
            continue
        if list(want) != list(have):
            diff = [f"{i}: {a!r} vs {b!r}" for i, (a, b) in enumerate(zip(want, have)) if a != b][:5]
            raise FeatureNamesMismatchError(
                f"{where}: the names of {key!r} differ from the checkpoint's, so its values would be read as other "
                f"objects. Checkpoint: {list(want)}; dataset: {list(have)}"
                + (f" (first differences, position: checkpoint vs dataset: {'; '.join(diff)})" if diff else "")
                + ". Use demonstrations recorded with the checkpoint's env and observation options.")


def _mlp(d_in: int, hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, hidden), nn.GELU(), nn.Linear(hidden, d_out))


class CameraCells(nn.Module):
    """A camera image ``(N, C, H, W)`` -> its trunk's feature-map cells as tokens ``(N, cells, d_model)``,
    each with a learned embedding of its place. Each distinct frame is encoded once (exact)."""

    def __init__(self, trunk: nn.Module, shape: tuple[int, int, int], d_model: int, dedup_frames: bool = True,
                 channels_last: bool = False):
        super().__init__()
        self.trunk, channels = feature_map(trunk)
        self.dedup_frames, self.channels_last = dedup_frames, channels_last
        with torch.no_grad():
            cells = self.trunk(torch.zeros(1, *shape)).shape[-2:]
        self.n_cells = int(cells[0] * cells[1])
        self.proj = nn.Linear(channels, d_model)
        self.place = nn.Parameter(torch.zeros(self.n_cells, d_model))

    def forward(self, img: Tensor) -> Tensor:
        if self.channels_last:
            img = img.contiguous(memory_format=torch.channels_last)
        f = encode_distinct_frames(self.trunk, img, self.dedup_frames)  # (N, channels, h, w)
        return self.proj(f.flatten(2).transpose(1, 2)) + self.place


class EntityTokenEncoder(ObservationInputs, nn.Module):
    """A step's observation ``{key: (*lead, *shape)}`` -> tokens ``(*lead, K, d_model)``: one per entity of
    ``observation.environment_state`` (each kind's shared MLP plus the entity's identity embedding), one per
    cell of each camera's feature map, then the robot's token (``observation.state``), last, so a causal
    decoder reads the whole step from it."""

    def __init__(self, env_key: str | None, layout: EntityLayout | None, robot_key: str | None, robot_dim: int,
                 image_shapes: dict[str, tuple[int, int, int]], d_model: int, hidden: int = 256,
                 trunk_factory=None, dedup_frames: bool = True, channels_last: bool = False):
        super().__init__()
        self.env_key, self.robot_key, self.layout = env_key, robot_key, layout
        self.image_shapes = {k: tuple(int(s) for s in v) for k, v in image_shapes.items()}
        self.state_dims = {}
        if robot_key is not None:
            self.state_dims[robot_key] = robot_dim
        if env_key is not None:
            if layout is None:
                raise ValueError("an environment-state input needs its entity layout (find_entities)")
            self.state_dims[env_key] = 1 + max(i for e in layout.entities for i in e.index)
            kinds = layout.kinds
            self.kind_of = [kinds.index(e.kind) for e in layout.entities]
            self.kind_mlp = nn.ModuleList(
                _mlp(len(next(e for e in layout.entities if e.kind == k).index), hidden, d_model) for k in kinds)
            for j, e in enumerate(layout.entities):
                self.register_buffer(f"index_{j}", torch.tensor(e.index, dtype=torch.long), persistent=False)
            self.identity = nn.Parameter(torch.randn(len(layout.entities), d_model) * 0.02)
        self.cameras = nn.ModuleList(CameraCells(trunk_factory(shape[0]), shape, d_model, dedup_frames, channels_last)
                                     for shape in self.image_shapes.values())
        self.camera_id = nn.Parameter(torch.randn(len(self.image_shapes), d_model) * 0.02)
        self.robot_mlp = _mlp(robot_dim, hidden, d_model) if robot_key is not None else None
        self.readout = nn.Parameter(torch.randn(d_model) * 0.02)  # marks the step's last token

    @property
    def tokens_per_step(self) -> int:
        n = len(self.layout.entities) if self.env_key is not None else 0
        return n + sum(c.n_cells for c in self.cameras) + 1

    def forward(self, obs: dict[str, Tensor], lead: int = 2) -> Tensor:
        """``obs[key]`` of shape ``(*lead_dims, *feature_shape)`` -> tokens ``(*lead_dims, K, d_model)``."""
        lead_shape = self.check(obs, lead)
        tokens = []
        if self.env_key is not None:
            x = obs[self.env_key].reshape(-1, self.state_dims[self.env_key]).float()
            for j, k in enumerate(self.kind_of):
                tokens.append((self.kind_mlp[k](x[:, getattr(self, f"index_{j}")]) + self.identity[j])[:, None])
        for (key, shape), cam, cid in zip(self.image_shapes.items(), self.cameras, self.camera_id, strict=True):
            tokens.append(cam(obs[key].reshape(-1, *shape).float()) + cid)
        last = self.readout
        if self.robot_mlp is not None:
            last = last + self.robot_mlp(obs[self.robot_key].reshape(-1, self.state_dims[self.robot_key]).float())
        else:
            last = last.expand(tokens[0].shape[0], -1)
        tokens.append(last[:, None])
        out = torch.cat(tokens, dim=1)
        return out.reshape(*lead_shape, *out.shape[1:])


class PromptMemory(nn.Module):
    """Per observation slot (each entity, each camera cell), a summary of what the prompt did with it.

    Duan et al. 2017 give each block its own context from the demonstration. Here one network, shared by all
    slots, reads at every prompt frame the slot's token, the robot's token, the action token and the frame's
    place in the prompt (0 first, 1 last), and the result is max-pooled over the valid frames: a slot the
    gripper closed on, or let go over, keeps that event, and with the place, when. The query steps add it to
    the same slot's token, so the robot token's attention can pick "the one acted on in the prompt" in one
    hop, for any object, in any combination. Nothing is declared and nothing but the action loss trains it.
    """

    def __init__(self, d_model: int, hidden: int):
        super().__init__()
        self.frame = _mlp(3 * d_model + 1, hidden, d_model)
        self.out = nn.Linear(d_model, d_model)

    def forward(self, obs_tokens: Tensor, act_tokens: Tensor, valid: Tensor) -> Tensor:
        """Prompt tokens ``obs (G, M, K, D)`` (the robot's last), ``act (G, M, D)``, ``valid (G, M)`` ->
        memory ``(G, K - 1, D)``, one per slot before the robot's."""
        G, M, K, D = obs_tokens.shape
        slots, robot = obs_tokens[:, :, :-1], obs_tokens[:, :, -1:]
        n = valid.long().sum(1, keepdim=True).clamp(min=2) - 1
        place = (valid.long().cumsum(1) - 1).clamp(min=0).float() / n  # (G, M): 0 at the first valid frame
        x = torch.cat([slots, robot.expand(-1, -1, K - 1, -1), act_tokens[:, :, None].expand(-1, -1, K - 1, -1),
                       place[:, :, None, None].expand(-1, -1, K - 1, 1)], dim=-1)
        f = self.frame(x).masked_fill(~valid[:, :, None, None], float("-inf")).amax(1)
        return self.out(torch.nan_to_num(f, neginf=0.0))  # a prompt with no valid frame summarises to out(0)


class StepPointerScore(nn.Module):
    """Scores a kind's members at every step: additive attention (Bahdanau et al. 2015) between the decoder's
    state at the step and each member's prompt memory.

    The entity pointer's default picks once per prompt (a member's memory alone), right when the task names
    one object for the whole episode. A task that uses the objects in turn (StackOrder: move one cube, then
    another) needs the pick to follow the episode's progress, which the decoder state carries; the member's
    memory carries what the prompt did with it, and when."""

    def __init__(self, d_model: int):
        super().__init__()
        self.key = nn.Linear(d_model, d_model)
        self.query = nn.Linear(d_model, d_model)
        self.score = nn.Linear(d_model, 1)

    def forward(self, members: Tensor, h: Tensor) -> Tensor:
        """Members' memory ``(B, M, D)`` and decoder states ``h (B, ..., D)`` -> logits ``(B, ..., M)``."""
        B, M, D = members.shape
        k = self.key(members).reshape(B, *[1] * (h.ndim - 2), M, D)
        return self.score(torch.tanh(k + self.query(h)[..., None, :])).squeeze(-1)
