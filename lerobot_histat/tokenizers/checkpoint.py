"""The action tokenizer inside a trained policy checkpoint, loaded on its own (for latent metrics).

A ``pretrained_model`` folder of ``icrt_histat`` or ``act_histat`` holds the tokenizer's config as the
``tokenizer`` entry of ``config.json`` and its weights under the policy's ``tokenizer.`` submodule in
``model.safetensors`` (``model.tokenizer.`` or ``action_encoder.tokenizer.``, whichever policy).
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

import draccus

from lerobot_histat.tokenizers.base import REGISTRY, ActionTokenizer, TokenizerConfig, make_tokenizer

logger = logging.getLogger(__name__)


def tokenizer_config_from_policy(entry: dict) -> TokenizerConfig:
    """The tokenizer config of a policy's ``config.json`` entry. Fields the tokenizer no longer has
    (``seq_len`` of per-action tokenizers, saved before it was removed) are dropped with a warning."""
    if "type" not in entry or entry["type"] not in REGISTRY:
        raise ValueError(f"config.json 'tokenizer' entry has type {entry.get('type')!r}; known: {sorted(REGISTRY)}")
    cls = TokenizerConfig.get_choice_class(entry["type"])
    known = {f.name for f in dataclasses.fields(cls)}
    dropped = sorted(set(entry) - known - {"type"})
    if dropped:
        logger.warning("tokenizer %s: ignoring saved fields %s (no longer options of this tokenizer)",
                       entry["type"], dropped)
    return draccus.decode(cls, {k: v for k, v in entry.items() if k in known})


def load_policy_tokenizer(path: str | Path) -> tuple[ActionTokenizer, str]:
    """``(tokenizer, state prefix)`` of a policy checkpoint (``path`` = its ``pretrained_model`` folder or
    that folder's ``model.safetensors``), weights loaded strictly, in eval mode."""
    from safetensors.torch import load_file

    path = Path(path)
    folder = path.parent if path.suffix == ".safetensors" else path
    weights = path if path.suffix == ".safetensors" else folder / "model.safetensors"
    cfg_path = folder / "config.json"
    if not weights.is_file() or not cfg_path.is_file():
        raise FileNotFoundError(f"{path}: need {weights} and {cfg_path} (a policy's pretrained_model folder)")
    entry = json.loads(cfg_path.read_text()).get("tokenizer")
    if not isinstance(entry, dict):
        raise ValueError(f"{cfg_path} has no 'tokenizer' entry: not a policy with an action tokenizer "
                         "(icrt_histat or act_histat)")
    tok = make_tokenizer(tokenizer_config_from_policy(entry))
    state = load_file(str(weights))
    prefixes = {k[: k.index("tokenizer.") + len("tokenizer.")] for k in state
                if k.startswith("tokenizer.") or ".tokenizer." in k}
    if len(prefixes) != 1:
        raise ValueError(f"{weights}: expected the keys of exactly one 'tokenizer.' submodule, found prefixes "
                         f"{sorted(prefixes) or 'none'}")
    prefix = prefixes.pop()
    tok.load_state_dict({k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}, strict=True)
    return tok.eval(), prefix
