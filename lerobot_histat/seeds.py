"""The seed ranges, in one place: which simulator seeds may be used for what.

Recordings, policy evaluations and expert checks in this package, its scripts and its benchmarks draw their
seeds from these ranges, so that no figure we report was measured on seeds a choice was made on:

- ``demonstrations``: expert episodes that become training data (episode ``i`` uses ``start + i``);
- ``validation``: every choice (learning rate, defaults, steps, early stopping, which run to keep);
- ``test``: reported figures only, looked at after the configuration is frozen;
- ``prompts``: demonstrations handed to an in-context policy at evaluation (layouts no rollout uses);
- ``expert_checks``: the scripted experts' own success measurements (``lerobot-histat experts``).

Ranges are ``SPAN`` seeds wide and disjoint (checked on import). A task family that needs a second block
inside a range (e.g. held-out pairs) offsets within it: CubeToZone's held-out pairs use ``start + 50_000``.
"""

from __future__ import annotations

SPAN = 100_000
#: first seed of each range
SEEDS: dict[str, int] = {
    "demonstrations": 0,
    "validation": 100_000,
    "test": 200_000,
    "prompts": 500_000,
    "expert_checks": 900_000,
}


def first_seed(purpose: str) -> int:
    """First seed of the range for ``purpose`` (one of :data:`SEEDS`)."""
    try:
        return SEEDS[purpose]
    except KeyError:
        raise ValueError(f"unknown seed range {purpose!r}; choose one of {sorted(SEEDS)}") from None


def seeds(purpose: str, n: int, offset: int = 0) -> list[int]:
    """``n`` consecutive seeds of a range, from ``offset`` into it; refuses to spill into the next range."""
    if n < 0 or offset < 0 or offset + n > SPAN:
        raise ValueError(f"{n} seeds from offset {offset} do not fit the {purpose!r} range ({SPAN} seeds)")
    start = first_seed(purpose) + offset
    return list(range(start, start + n))


def purpose_of(seed: int) -> str:
    """Which range a seed belongs to (``ValueError`` for a seed outside every range)."""
    for name, start in SEEDS.items():
        if start <= seed < start + SPAN:
            return name
    raise ValueError(f"seed {seed} is in no range of lerobot_histat.seeds ({SEEDS}, {SPAN} wide)")


def _check() -> None:
    starts = sorted(SEEDS.values())
    if any(b - a < SPAN for a, b in zip(starts, starts[1:])):
        raise AssertionError(f"seed ranges overlap: {SEEDS} with span {SPAN}")


_check()
