"""The seed ranges, in one place: which simulator seeds may be used for what.

Recordings, policy evaluations and expert checks in this package, its scripts and its benchmarks draw their
seeds from these ranges, so that no figure we report was measured on seeds a choice was made on:

- ``demonstrations``: expert episodes that become training data (episode ``i`` uses ``start + i``);
- ``validation``: every choice (learning rate, defaults, steps, early stopping, which run to keep);
- ``test``: reported figures only, looked at after the configuration is frozen (from 300000);
- ``prompts``: demonstrations handed to an in-context policy at evaluation (layouts no rollout uses);
- ``expert_checks``: the scripted experts' own success measurements (``lerobot-histat experts``).

Retired ranges (:data:`RETIRED`) keep their seeds classified (:func:`purpose_of`) so that results measured
on them stay readable, but no new figure is reported on them:

- ``test_2026`` (200000-299999), the test range until it was found tainted for PickCube: the ICRT defaults
  (learning rate and schedule, dropout, demonstrations) were chosen on 2026-12-13 partly on PickCube seeds
  200000-200099 (``results/icrt_defaults_search.md``). Every figure measured there before the change is
  labelled with this name; ``test`` moved to 300000.

Ranges are ``SPAN`` seeds wide and disjoint (checked on import). A task family that needs a second block
inside a range (e.g. held-out pairs) offsets within it: CubeToZone's held-out pairs use ``start + 50_000``.
"""

from __future__ import annotations

from collections.abc import Iterable

SPAN = 100_000
#: first seed of each range
SEEDS: dict[str, int] = {
    "demonstrations": 0,
    "validation": 100_000,
    "test_2026": 200_000,  # retired: see RETIRED
    "test": 300_000,
    "prompts": 500_000,
    "expert_checks": 900_000,
}
#: ranges no new figure is reported on, and why (their seeds stay classified by :func:`purpose_of`)
RETIRED: dict[str, str] = {
    "test_2026": ("the test range until 2026-12; tainted for PickCube: the ICRT defaults were chosen partly on "
                  "PickCube seeds 200000-200099 (results/icrt_defaults_search.md); the test range is now "
                  "300000+"),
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
    """Which range a seed belongs to, retired ones included (``ValueError`` for a seed outside every range)."""
    for name, start in SEEDS.items():
        if start <= seed < start + SPAN:
            return name
    raise ValueError(f"seed {seed} is in no range of lerobot_histat.seeds ({SEEDS}, {SPAN} wide)")


def range_of(seed_list: Iterable[int]) -> str:
    """The one range all of ``seed_list`` belong to (``ValueError`` when they span several, or none is given)."""
    names = {purpose_of(int(s)) for s in seed_list}
    if len(names) != 1:
        raise ValueError(f"the seeds are in {len(names)} ranges ({sorted(names)}), not in one")
    return names.pop()


def describe(purpose: str) -> str:
    """``"test (300000+)"``; a retired range says why it is retired."""
    text = f"{purpose} ({first_seed(purpose)}+)"
    return f"{text}, retired: {RETIRED[purpose]}" if purpose in RETIRED else text


def _check() -> None:
    starts = sorted(SEEDS.values())
    if any(b - a < SPAN for a, b in zip(starts, starts[1:])):
        raise AssertionError(f"seed ranges overlap: {SEEDS} with span {SPAN}")
    if not set(RETIRED) <= set(SEEDS):
        raise AssertionError(f"retired ranges {sorted(set(RETIRED) - set(SEEDS))} are not in SEEDS")


_check()
