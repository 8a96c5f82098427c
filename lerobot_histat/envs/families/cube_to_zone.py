"""The CubeToZone task family: which cube goes to which zone is said only by the prompt.

Every episode shows three cubes (red, green, blue) and three flat target zones (yellow, purple, white), all
randomly placed; a task is a (cube, zone) pair, so there are nine: ``CubeToZone-<cube>-<zone>-v1``, e.g.
``CubeToZone-red-yellow-v1`` ("put the red cube in the yellow zone"). The scene's layout depends on the seed
only, never on the pair, so two variants reset with the same seed give the same observation: a policy can
learn the task only from its prompt (ICRT, Fu et al. 2024, made the same point with multi-task scenes).

The train / held-out split lives in ``cube_to_zone.json`` beside this file and the seed ranges in
``lerobot_histat/seeds.py``, the one place each that the demo, the benchmarks and the tests read them from.
This module imports no simulator.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from lerobot_histat.envs.families.spec import read_family_spec
from lerobot_histat.seeds import first_seed

__all__ = ["CUBE_TO_ZONE", "TaskFamily", "TaskVariant"]


@dataclass(frozen=True)
class TaskVariant:
    """One (cube, zone) pair of a family."""

    family: str
    cube: str
    zone: str

    @property
    def task(self) -> str:
        """The env task id, ``--env.task=<this>``."""
        return f"{self.family}-{self.cube}-{self.zone}-v1"

    @property
    def description(self) -> str:
        """The task text a dataset episode carries (and lerobot-eval hands the policy)."""
        return f"put the {self.cube} cube in the {self.zone} zone"


@dataclass(frozen=True)
class TaskFamily:
    """Names, split and seed ranges of a family, read from its JSON file."""

    name: str
    cubes: tuple[str, ...]
    zones: tuple[str, ...]
    train_pairs: tuple[tuple[str, str], ...]
    held_out_pairs: tuple[tuple[str, str], ...]
    seeds: dict[str, int]
    #: steps a demonstration goes on after the env's success (``lerobot-histat-record --after_success_steps``):
    #: the release and back-off, without which no policy learnt to let go
    after_success_steps: int = 0
    #: prompt frames the policy reads (``--policy.max_prompt_steps``), chosen on validation seeds
    #: (docs/in_context.md); 0 = the policy's default
    max_prompt_steps: int = 0

    @classmethod
    def from_json(cls, filename: str) -> TaskFamily:
        spec, shared = read_family_spec(filename)
        fam = cls(
            name=spec["family"], cubes=tuple(spec["cubes"]), zones=tuple(spec["zones"]),
            train_pairs=tuple(tuple(p) for p in spec["train"]),
            held_out_pairs=tuple(tuple(p) for p in spec["held_out"]), **shared,
        )
        fam.check()
        return fam

    def check(self) -> None:
        """The split must cover every pair once, and training must show every cube and every zone."""
        every = set(self.variants_pairs())
        train, held = set(self.train_pairs), set(self.held_out_pairs)
        if train & held or train | held != every:
            raise ValueError(f"{self.name}: train and held-out pairs must split the {len(every)} pairs, got "
                             f"train={sorted(train)} held_out={sorted(held)}")
        if {c for c, _ in train} != set(self.cubes) or {z for _, z in train} != set(self.zones):
            raise ValueError(f"{self.name}: every cube and every zone must appear in a training pair")

    @cached_property
    def variants(self) -> dict[str, TaskVariant]:
        """Task id -> variant, for all pairs."""
        out = {}
        for c in self.cubes:
            for z in self.zones:
                v = TaskVariant(self.name, c, z)
                out[v.task] = v
        return out

    @property
    def one_hot_names(self) -> list[str]:
        """Names of :meth:`one_hots`' values: ``task_cube_<cube>``..., then ``task_zone_<zone>``..."""
        return [f"task_cube_{c}" for c in self.cubes] + [f"task_zone_{z}" for z in self.zones]

    def one_hots(self, variant: TaskVariant) -> np.ndarray:
        """The pair said in numbers (the oracle's observation): cube one-hot, then zone one-hot (float32)."""
        return np.concatenate([np.eye(len(self.cubes), dtype=np.float32)[self.cubes.index(variant.cube)],
                               np.eye(len(self.zones), dtype=np.float32)[self.zones.index(variant.zone)]])

    @property
    def object_groups(self) -> list[str]:
        """The policy's object pointer groups (``--policy.object_pointer_groups``): the cubes, the zones, as
        the environment-state feature names spell them."""
        return [",".join(f"{c}_cube" for c in self.cubes), ",".join(f"{z}_zone" for z in self.zones)]

    @property
    def entity_pointer_args(self) -> list[str]:
        """``icrt_histat`` options for the general path's entity pointer on this family: none (one pick per kind
        per prompt: a task names one cube and one zone for the whole episode)."""
        return []

    @property
    def record_args(self) -> list[str]:
        """``lerobot-histat-record`` options the family's demonstrations are recorded with."""
        return [f"--after_success_steps={self.after_success_steps}"] if self.after_success_steps else []

    def policy_args(self, use_prompt: bool = True) -> list[str]:
        """``icrt_histat`` options the family is trained with: the object pointer over the cubes and the zones,
        picking from the prompt (from the decoder state for a policy without prompts: the BC baseline)."""
        return [f"--policy.object_pointer_groups={json.dumps(self.object_groups)}",
                f"--policy.object_pointer_source={'prompt' if use_prompt else 'decoder'}"]

    def variants_pairs(self) -> list[tuple[str, str]]:
        """Every (cube, zone) pair, cubes first."""
        return [(c, z) for c in self.cubes for z in self.zones]

    def variant(self, cube: str, zone: str) -> TaskVariant:
        return self.variants[TaskVariant(self.name, cube, zone).task]

    @property
    def train(self) -> list[TaskVariant]:
        return [self.variant(c, z) for c, z in self.train_pairs]

    @property
    def held_out(self) -> list[TaskVariant]:
        return [self.variant(c, z) for c, z in self.held_out_pairs]

    def rollout_seeds(self, purpose: str, held_out: bool, k: int, n: int) -> list[int]:
        """Seeds of ``n`` rollouts of the ``k``-th pair of the trained (or held-out) column, in the
        ``purpose`` range of ``lerobot_histat.seeds``: held-out pairs from 50000 into the range, each pair's
        layouts 1000 after the previous pair's, the same for every row of a table (paired rows)."""
        start = first_seed(purpose) + (50_000 if held_out else 0) + 1_000 * k
        return list(range(start, start + n))

    def by_description(self, text: str) -> TaskVariant:
        for v in self.variants.values():
            if v.description == text.strip():
                return v
        raise KeyError(f"{text!r} is not a {self.name} task; the tasks are "
                       f"{[v.description for v in self.variants.values()]}")


CUBE_TO_ZONE = TaskFamily.from_json("cube_to_zone.json")
