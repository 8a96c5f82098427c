"""Reading a family's JSON file: the fields every in-context family shares (no simulator imported)."""

from __future__ import annotations

import json
from importlib import resources

from lerobot_histat.seeds import SEEDS


def read_family_spec(filename: str) -> tuple[dict, dict]:
    """``(spec, shared)``: the parsed ``lerobot_histat/envs/families/<filename>``, and the keyword arguments
    every family dataclass takes from it: the package-wide seed ranges (``lerobot_histat/seeds.py``) under
    the names the family scripts use, ``after_success_steps`` and ``max_prompt_steps`` (0 when absent)."""
    spec = json.loads(resources.files(__package__).joinpath(filename).read_text())
    shared = {
        "seeds": {"train_demos": SEEDS["demonstrations"], "prompt_demos": SEEDS["prompts"],
                  "validation": SEEDS["validation"], "test": SEEDS["test"]},
        "after_success_steps": int(spec.get("after_success_steps", 0)),
        "max_prompt_steps": int(spec.get("max_prompt_steps", 0)),
    }
    return spec, shared
