"""Attempt counters per task (``meta/histat_recording.json``), so that a resumed run never repeats a seed.

The file is written before each attempt (the seed counts as used before it runs) and after it (the
seed's outcome), always atomically.
"""

from __future__ import annotations

import json
from pathlib import Path

from lerobot_histat.atomic_write import write_text_atomically
from lerobot_histat.datasets.recording.dataset_root import SIDECAR


def load_sidecar(root: Path) -> dict:
    path = root / SIDECAR
    if not path.exists():
        return {"version": 1, "tasks": {}}
    with open(path) as f:
        return json.load(f)


def save_sidecar(root: Path, data: dict) -> None:
    """Atomic write (tmp + rename) so a crash never leaves a half-written counter file."""
    write_text_atomically(root / SIDECAR, json.dumps(data, indent=1))


def next_seed(state: dict, base_seed: int) -> int:
    """Next unused seed ``base_seed + attempt`` for a task's sidecar ``state`` (mutated)."""
    tried = set(state.setdefault("seeds_tried", []))
    attempt = state.setdefault("attempts", 0)
    seed = base_seed + attempt
    while seed in tried:
        attempt += 1
        seed = base_seed + attempt
    state["attempts"] = attempt + 1
    state["seeds_tried"].append(seed)
    return seed
