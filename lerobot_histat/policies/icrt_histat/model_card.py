"""Model card (the Hub repository's README.md) for a trained ``icrt_histat`` policy.

LeRobot's ``PreTrainedPolicy.push_model_to_hub`` calls ``self.generate_model_card(...)``; its default
card only knows LeRobot's own policies and says nothing about the action tokenizer or the prompt
(in-context) setup, and it calls ``ModelCard.validate()``, which is a network request. The policy
overrides ``generate_model_card`` to call :func:`build_model_card` here, which

- says what the policy is (ICRT-style in-context imitation policy, prompt + query sequence),
- which action tokenizer it was trained with (``config.tokenizer.type``) and what that tokenizer is,
- which dataset it was trained on (repo id, episodes, frames, tasks) and how it was trained,
- how to load and run it, including where the prompt demonstrations come from at inference.

It never touches the network: the YAML header is checked locally by parsing the rendered card back.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from huggingface_hub import ModelCard, ModelCardData

if TYPE_CHECKING:  # imports only for type hints; keep this module import-light
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

logger = logging.getLogger(__name__)

POLICY_TYPE = "icrt_histat"

# One line per tokenizer the policy can be trained with (``--policy.tokenizer.type=...``).
TOKENIZER_DESCRIPTIONS: dict[str, str] = {
    "histat": "HiST-AT, the hierarchical spatiotemporal action tokenizer (two-level vector quantisation "
    "with a Lipschitz-constrained encoder and temporal conditioning; the paper's method)",
    "lipvq": "LipVQ-VAE: a VQ-VAE whose encoder ends in a Lipschitz-constrained linear layer, with one flat "
    "codebook",
    "vq": "VQ-VAE: a plain vector-quantised autoencoder with one flat codebook",
    "lfq": "LFQ-VAE: lookup-free quantisation (each latent dimension quantised to its sign, MAGVIT-v2)",
    "fast": "FAST: DCT of action chunks, scaled and rounded, then byte-pair encoded (fitted on the dataset)",
    "bin": "uniform per-dimension binning of normalised actions (bin edges fitted on the dataset)",
    "mlp": "a continuous MLP action encoder (no quantisation; ICRT's original action tokens)",
}

# Config fields worth showing, in this order, when the config has them (the policy's config owns
# the names; a missing field is simply skipped so the card never breaks a push).
_ARCHITECTURE_FIELDS: tuple[str, ...] = (
    "d_model",
    "n_layers",
    "n_heads",
    "dropout",
    "max_seq_len",
    "chunk_size",
    "n_action_steps",
    "n_query_steps",
    "max_prompt_steps",
    "prompt_subsample",
    "use_prompt",
    "detach_action_tokens",
    "temporal_ensemble_coeff",
    "vision_backbone",
)
_PROMPT_FIELDS: tuple[str, ...] = (
    "prompt_dataset_repo_id",
    "prompt_dataset_root",
    "prompt_task",
    "prompt_episode",
)

_TEMPLATE = """---
{{ card_data }}
---

# {{ title }}

This is an **ICRT-style in-context imitation-learning policy** (LeRobot policy type `{{ policy_type }}`,
from the `lerobot_policy_icrt_histat` plugin) whose action tokens come from the
**`{{ tokenizer_type }}`** action tokenizer: {{ tokenizer_description }}.

The policy is a causal transformer over one interleaved sequence: a *prompt* demonstration of the task
`[o_1, a_1, ..., o_M, a_M]` followed by the current episode (the *query*). The output at each query
observation token predicts a chunk of future actions. At inference the prompt is encoded once into
the key/value cache, then each new observation (and each executed action) is appended step by step,
so the prompt selects which task to do.

## Action tokenizer

| | |
| --- | --- |
| Type | `{{ tokenizer_type }}` |
{% for k, v in tokenizer_fields.items() %}| {{ k }} | `{{ v }}` |
{% endfor %}
{% if dataset %}
## Training dataset

- **Repository:** `{{ dataset.repo_id }}`
- **Episodes:** {{ dataset.episodes }}
- **Frames:** {{ dataset.frames }}
- **Frame rate:** {{ dataset.fps }} FPS
{% if dataset.tasks %}- **Tasks ({{ dataset.tasks | length }}):** {% for task in dataset.tasks %}"{{ task }}"{% if not loop.last %}, {% endif %}{% endfor %}
{% endif %}{% else %}
## Training dataset

- **Repository:** `{{ dataset_repo_id }}`
{% endif %}
{% if training %}
## Training

| Setting | Value |
| --- | --- |
{% for k, v in training.items() %}| {{ k }} | {{ v }} |
{% endfor %}{% endif %}
## Model

| Setting | Value |
| --- | --- |
{% for k, v in architecture.items() %}| `{{ k }}` | `{{ v }}` |
{% endfor %}
{% if input_features or output_features %}
## Inputs and outputs

| Feature | Kind | Type | Shape |
| --- | --- | --- | --- |
{% for name, ft in input_features.items() %}| `{{ name }}` | input | {{ ft.type }} | `{{ ft.shape }}` |
{% endfor %}{% for name, ft in output_features.items() %}| `{{ name }}` | output | {{ ft.type }} | `{{ ft.shape }}` |
{% endfor %}{% endif %}
## Prompts at inference

`reset()` picks a prompt demonstration for the task text LeRobot passes with the observation and
encodes it once. By default it comes from the training dataset, which must be on disk (the root is the
path on the machine that trained the policy):
{% for k, v in prompt_fields.items() %}
- `{{ k }}`: `{{ v }}`{% endfor %}

Other prompts: override these config fields (e.g. `--policy.prompt_dataset_root=...`) or call
`policy.set_prompt(...)` from Python.

## How to use

```bash
pip install lerobot_policy_icrt_histat   # registers the policy type with LeRobot
lerobot-eval --policy.path={{ repo_id }} --env.type=<maniskill|robosuite> --env.task=<task>
```

```python
from lerobot.policies.factory import make_pre_post_processors
from lerobot_histat.policies.icrt_histat import ICRTHistatPolicy

policy = ICRTHistatPolicy.from_pretrained("{{ repo_id }}")
preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path="{{ repo_id }}")
policy.reset()
action = postprocessor(policy.select_action(preprocessor(observation)))
```

Train your own:

```bash
lerobot-train --policy.type={{ policy_type }} --policy.tokenizer.type={{ tokenizer_type }} \\
  --dataset.repo_id={{ dataset_repo_id }} --policy.repo_id=<hf_user>/<repo>
```

## Citation

HiST-AT: *A Hierarchical Spatiotemporal Action Tokenizer for In-Context Imitation Learning in
Robotics*. ICRT: Fu et al., *In-Context Imitation Learning via Next-Token Prediction*, 2024.
"""


@dataclass
class CardInputs:
    """Everything the card shows, as plain values (strings, numbers, small dicts)."""

    repo_id: str
    dataset_repo_id: str
    tokenizer_type: str
    tokenizer_fields: dict[str, Any] = field(default_factory=dict)
    architecture: dict[str, Any] = field(default_factory=dict)
    prompt_fields: dict[str, Any] = field(default_factory=dict)
    training: dict[str, Any] | None = None
    dataset: dict[str, Any] | None = None
    input_features: dict[str, dict[str, Any]] = field(default_factory=dict)
    output_features: dict[str, dict[str, Any]] = field(default_factory=dict)


def tokenizer_type_of(config: PreTrainedConfig) -> str:
    """The tokenizer choice name of an ``icrt_histat`` config (``config.tokenizer.type``)."""
    tok = getattr(config, "tokenizer", None)
    if tok is None:
        raise ValueError(
            f"config of type {type(config).__name__} has no 'tokenizer' field; build_model_card is for "
            "icrt_histat configs (pass tokenizer_type=... explicitly for anything else)."
        )
    return str(tok.type)


def training_info(cfg: TrainPipelineConfig | None, num_processes: int | None = None) -> dict[str, Any] | None:
    """The training settings worth a line on the card, from a LeRobot ``TrainPipelineConfig``."""
    if cfg is None:
        return None
    from lerobot import __version__ as lerobot_version

    try:
        from lerobot_histat import __version__ as histat_version
    except ImportError:  # pragma: no cover - the plugin is what calls us
        histat_version = "unknown"
    optimizer = getattr(cfg, "optimizer", None)
    info: dict[str, Any] = {
        "Training steps": cfg.steps,
        "Batch size (per process)": cfg.batch_size,
    }
    if num_processes is not None:
        info["Processes"] = num_processes
    if optimizer is not None:
        info["Optimizer"] = getattr(optimizer, "type", type(optimizer).__name__)
        info["Learning rate"] = getattr(optimizer, "lr", None)
    info["Seed"] = cfg.seed
    info["LeRobot version"] = lerobot_version
    info["lerobot-histat version"] = histat_version
    return {k: v for k, v in info.items() if v is not None}


def dataset_info(dataset_meta: LeRobotDatasetMetadata | None) -> dict[str, Any] | None:
    """Repo id, size and task list of the training dataset, from its LeRobot metadata."""
    if dataset_meta is None:
        return None
    return {
        "repo_id": dataset_meta.repo_id,
        "episodes": dataset_meta.total_episodes,
        "frames": dataset_meta.total_frames,
        "fps": dataset_meta.fps,
        "tasks": [str(t) for t in dataset_meta.tasks.index],
    }


def _features(features: dict | None) -> dict[str, dict[str, Any]]:
    out = {}
    for name, ft in (features or {}).items():
        ftype = getattr(ft, "type", None)
        out[name] = {"type": getattr(ftype, "value", str(ftype)), "shape": tuple(getattr(ft, "shape", ()))}
    return out


def _pick(obj: Any, names: tuple[str, ...]) -> dict[str, Any]:
    return {n: getattr(obj, n) for n in names if hasattr(obj, n)}


def card_inputs(
    config: PreTrainedConfig,
    dataset_repo_id: str,
    tokenizer_type: str | None = None,
    cfg: TrainPipelineConfig | None = None,
    dataset_meta: LeRobotDatasetMetadata | None = None,
    num_processes: int | None = None,
) -> CardInputs:
    """Collect the card's content from the policy config, the training config and dataset metadata."""
    if not dataset_repo_id:
        raise ValueError("dataset_repo_id is empty; pass the repo id of the dataset the policy was trained on")
    tokenizer_type = tokenizer_type or tokenizer_type_of(config)
    tok_cfg = getattr(config, "tokenizer", None)
    tok_fields: dict[str, Any] = {}
    if tok_cfg is not None:
        # Show the tokenizer's own scalar settings (codebook sizes, seq_len, ...), not nested objects.
        for k, v in vars(tok_cfg).items():
            if not k.startswith("_") and isinstance(v, (int, float, str, bool, tuple, list)):
                tok_fields[k] = v
    return CardInputs(
        repo_id=getattr(config, "repo_id", None) or "<hf_user>/<repo>",
        dataset_repo_id=dataset_repo_id,
        tokenizer_type=tokenizer_type,
        tokenizer_fields=tok_fields,
        architecture={k: v for k, v in _pick(config, _ARCHITECTURE_FIELDS).items()
                      # the camera backbone only matters when the policy has cameras
                      if k != "vision_backbone" or getattr(config, "image_features", None)},
        prompt_fields=_pick(config, _PROMPT_FIELDS) or {"prompt_dataset_repo_id": dataset_repo_id},
        training=training_info(cfg, num_processes),
        dataset=dataset_info(dataset_meta),
        input_features=_features(getattr(config, "input_features", None)),
        output_features=_features(getattr(config, "output_features", None)),
    )


def build_model_card(
    config: PreTrainedConfig,
    dataset_repo_id: str,
    tokenizer_type: str | None = None,
    cfg: TrainPipelineConfig | None = None,
    dataset_meta: LeRobotDatasetMetadata | None = None,
    license: str | None = None,
    tags: list[str] | None = None,
    num_processes: int | None = None,
) -> ModelCard:
    """The Hub model card of an ``icrt_histat`` policy, rendered offline.

    Args:
        config: the policy config (``policy.config``).
        dataset_repo_id: repo id of the training dataset (``cfg.dataset.repo_id``).
        tokenizer_type: defaults to ``config.tokenizer.type``.
        cfg: LeRobot's train config, for the training table (optional).
        dataset_meta: LeRobot dataset metadata, for episodes/frames/tasks (optional).
        license, tags: Hub metadata (defaults: ``config.license`` or apache-2.0; ``config.tags``).
        num_processes: distributed world size the policy was trained with (optional).
    """
    inputs = card_inputs(config, dataset_repo_id, tokenizer_type, cfg, dataset_meta, num_processes)
    description = TOKENIZER_DESCRIPTIONS.get(inputs.tokenizer_type)
    if description is None:
        logger.warning("no description for tokenizer type %r in the model card", inputs.tokenizer_type)
        description = "a custom action tokenizer"
    tags = sorted(
        set(tags or getattr(config, "tags", None) or [])
        | {"robotics", "lerobot", POLICY_TYPE, "in-context-imitation-learning", "action-tokenizer",
           f"tokenizer-{inputs.tokenizer_type}"}
    )
    card_data = ModelCardData(
        license=license or getattr(config, "license", None) or "apache-2.0",
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=tags,
        model_name=POLICY_TYPE,
        datasets=[dataset_repo_id],
    )
    card = ModelCard.from_template(
        card_data,
        template_str=_TEMPLATE,
        title=f"ICRT in-context policy with the {inputs.tokenizer_type} action tokenizer",
        policy_type=POLICY_TYPE,
        tokenizer_description=description,
        **vars(inputs),
    )
    # Local stand-in for ModelCard.validate() (a network call): the header must parse back.
    parsed = ModelCard(str(card))
    if parsed.data.to_dict().get("library_name") != "lerobot":
        raise RuntimeError("model card YAML header did not round-trip; this is a bug in model_card.py")
    return card
