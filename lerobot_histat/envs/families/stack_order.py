"""The StackOrder task family: the order of the whole demonstration says the task (Duan et al. 2017).

Every episode shows three cubes (red, green, blue), randomly placed apart on the table; a task is a tower
order (bottom, middle, top), so there are six: ``StackOrder-<bottom>-<middle>-<top>-v1``, e.g.
``StackOrder-red-blue-green-v1`` ("stack the blue cube on the red cube, then the green cube on the blue
cube").
Unlike CubeToZone, no single object names the task: each cube is moved, or stood on, in some order, and only
the sequence of the demonstration tells the orders apart. The layout depends on the seed only, never on the
order, so two variants reset with the same seed give the same observation.

Success is judged by the simulator per stage (``stack_order_scene.py``): stage 1 = the middle cube resting
on the bottom one, stage 2 = the top cube resting on the middle one while stage 1 holds. The scene's
``info["on"]`` (3 x 3 bools, cube i resting on cube j, colour order) scores a rollout against any order:
:func:`stages_completed`.

The train / held-out split lives in ``stack_order.json`` beside this file and the seed ranges in
``lerobot_histat/seeds.py`` (the same ranges as CubeToZone). This module imports no simulator.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from lerobot_histat.envs.families.spec import read_family_spec
from lerobot_histat.seeds import first_seed

__all__ = ["HEIGHTS", "STACK_ORDER", "StackOrderFamily", "StackOrderVariant", "stacked_order",
           "stages_completed"]

#: the three heights of a tower, bottom first
HEIGHTS = ("bottom", "middle", "top")


@dataclass(frozen=True)
class StackOrderVariant:
    """One tower order of the family: ``order = (bottom, middle, top)`` cube colours."""

    family: str
    order: tuple[str, str, str]

    @property
    def bottom(self) -> str:
        return self.order[0]

    @property
    def middle(self) -> str:
        return self.order[1]

    @property
    def top(self) -> str:
        return self.order[2]

    @property
    def task(self) -> str:
        """The env task id, ``--env.task=<this>``."""
        return f"{self.family}-{'-'.join(self.order)}-v1"

    @property
    def description(self) -> str:
        """The task text a dataset episode carries (and lerobot-eval hands the policy)."""
        return (f"stack the {self.middle} cube on the {self.bottom} cube, "
                f"then the {self.top} cube on the {self.middle} cube")


@dataclass(frozen=True)
class StackOrderFamily:
    """Names, split and seed ranges of the StackOrder family, read from its JSON file."""

    name: str
    cubes: tuple[str, ...]
    train_orders: tuple[tuple[str, str, str], ...]
    held_out_orders: tuple[tuple[str, str, str], ...]
    seeds: dict[str, int]
    #: steps a demonstration goes on after the env's success (``lerobot-histat-record --after_success_steps``)
    after_success_steps: int = 0
    #: prompt frames the policy reads (``--policy.max_prompt_steps``); 0 = the policy's default (not chosen)
    max_prompt_steps: int = 0

    @classmethod
    def from_json(cls, filename: str) -> StackOrderFamily:
        spec, shared = read_family_spec(filename)
        fam = cls(
            name=spec["family"], cubes=tuple(spec["cubes"]),
            train_orders=tuple(tuple(o) for o in spec["train"]),
            held_out_orders=tuple(tuple(o) for o in spec["held_out"]), **shared,
        )
        fam.check()
        return fam

    def check(self) -> None:
        """The split must cover every order once, and training must show every cube at every height."""
        every = set(self.orders())
        train, held = set(self.train_orders), set(self.held_out_orders)
        if train & held or train | held != every:
            raise ValueError(f"{self.name}: train and held-out orders must split the {len(every)} orders, "
                             f"got train={sorted(train)} held_out={sorted(held)}")
        for h, height in enumerate(HEIGHTS):
            if {o[h] for o in train} != set(self.cubes):
                seen = sorted({o[h] for o in train})
                raise ValueError(f"{self.name}: every cube must appear at every height in a training order; "
                                 f"the {height} of the training orders is only {seen}")

    def orders(self) -> list[tuple[str, str, str]]:
        """Every tower order (bottom, middle, top), in ``itertools.permutations`` order of the colours."""
        return list(itertools.permutations(self.cubes))

    @cached_property
    def variants(self) -> dict[str, StackOrderVariant]:
        """Task id -> variant, for all orders."""
        out = {}
        for order in self.orders():
            v = StackOrderVariant(self.name, order)
            out[v.task] = v
        return out

    def variant(self, bottom: str, middle: str, top: str) -> StackOrderVariant:
        return self.variants[StackOrderVariant(self.name, (bottom, middle, top)).task]

    @property
    def train(self) -> list[StackOrderVariant]:
        return [self.variant(*o) for o in self.train_orders]

    @property
    def held_out(self) -> list[StackOrderVariant]:
        return [self.variant(*o) for o in self.held_out_orders]

    def order_indices(self, variant: StackOrderVariant) -> tuple[int, int, int]:
        """(bottom, middle, top) as indices into :attr:`cubes` (colour order)."""
        return tuple(self.cubes.index(c) for c in variant.order)

    # -- observation ---------------------------------------------------------------------------------
    @property
    def state_blocks(self) -> tuple[tuple[str, int], ...]:
        """``environment_state`` blocks: each cube's pose (7), then the TCP-to-cube offsets (3), colour order
        (CubeToZone's names, so a rule over feature names finds the cubes as entities)."""
        return (tuple((f"{c}_cube_pose", 7) for c in self.cubes)
                + tuple((f"tcp_to_{c}_cube", 3) for c in self.cubes))

    @property
    def one_hot_names(self) -> list[str]:
        """Names of :meth:`one_hots`' values: ``task_bottom_<cube>``..., ``task_middle_<cube>``...,
        ``task_top_<cube>``..."""
        return [f"task_{h}_{c}" for h in HEIGHTS for c in self.cubes]

    def one_hots(self, variant: StackOrderVariant) -> np.ndarray:
        """The order said in numbers (the oracle's observation, ``--env.task_in_state=true``): a cube one-hot
        per height, bottom first (9 float32)."""
        eye = np.eye(len(self.cubes), dtype=np.float32)
        return np.concatenate([eye[i] for i in self.order_indices(variant)])

    # -- recording and training options ----------------------------------------------------------------
    @property
    def object_groups(self) -> list[str]:
        """The policy's object pointer groups (``--policy.object_pointer_groups``): the cubes."""
        return [",".join(f"{c}_cube" for c in self.cubes)]

    @property
    def entity_pointer_args(self) -> list[str]:
        """``icrt_histat`` options for the general path's entity pointer on this family: a tower uses the cubes
        in turn, so the pick is made again at every step, and two picks (the cube to move, the cube to set it
        on)."""
        return ["--policy.entity_pointer_per_step=true", "--policy.entity_pointer_heads=2"]

    @property
    def record_args(self) -> list[str]:
        """``lerobot-histat-record`` options the family's demonstrations are recorded with."""
        return [f"--after_success_steps={self.after_success_steps}"] if self.after_success_steps else []

    def rollout_seeds(self, purpose: str, held_out: bool, k: int, n: int) -> list[int]:
        """Seeds of ``n`` rollouts of the ``k``-th order of the trained (or held-out) column, in the
        ``purpose`` range of ``lerobot_histat.seeds``, laid out as CubeToZone's: held-out orders from 50000
        into the range, each order's layouts 1000 after the previous order's."""
        start = first_seed(purpose) + (50_000 if held_out else 0) + 1_000 * k
        return list(range(start, start + n))

    def by_description(self, text: str) -> StackOrderVariant:
        for v in self.variants.values():
            if v.description == text.strip():
                return v
        raise KeyError(f"{text!r} is not a {self.name} task; the tasks are "
                       f"{[v.description for v in self.variants.values()]}")

    # -- scoring ---------------------------------------------------------------------------------------
    def stages_completed(self, on: np.ndarray, variant: StackOrderVariant) -> int:
        """:func:`stages_completed` for a variant of this family."""
        return stages_completed(on, self.order_indices(variant))


def stages_completed(on: np.ndarray, order) -> int:
    """Stages of the tower ``order`` (bottom, middle, top cube indices) that an ``on`` matrix shows done.

    ``on[i, j]``: cube i rests on cube j (released, still; the scene's ``info["on"]``). Stage 1 is the middle
    cube on the bottom one, stage 2 the top cube on the middle one while stage 1 holds; 0, 1 or 2. A top cube
    on the middle one with the middle one not on the bottom one counts nothing: the order says which first.
    """
    on = np.asarray(on, dtype=bool)
    if on.shape != (3, 3):
        raise ValueError(f"on must be a 3 x 3 matrix (cube i on cube j), got shape {on.shape}")
    bottom, middle, top = (int(i) for i in order)
    if len({bottom, middle, top}) != 3:
        raise ValueError(f"an order names three different cubes, got {order}")
    if not on[middle, bottom]:
        return 0
    return 2 if on[top, middle] else 1


def stacked_order(on: np.ndarray) -> tuple[int, int, int] | None:
    """The full tower an ``on`` matrix shows, as (bottom, middle, top) cube indices, or None (none of 3)."""
    for order in itertools.permutations(range(3)):
        if stages_completed(on, order) == 2:
            return order
    return None


STACK_ORDER = StackOrderFamily.from_json("stack_order.json")
