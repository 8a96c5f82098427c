"""Hub model cards (the repository's README.md) for the plugin's policies, rendered offline.

LeRobot's ``PreTrainedPolicy.push_model_to_hub`` calls ``policy.generate_model_card(dataset_repo_id,
model_type, license, tags, cfg=..., dataset_meta=...)``. Its default card only knows LeRobot's own
policies, says nothing about the action tokenizer, and calls ``ModelCard.validate()`` (a network
request). A policy of this plugin overrides ``generate_model_card`` to call :func:`build_model_card`
with its :class:`PolicyCardSpec` (what the policy is, its own sections, which config fields to show);
the rest is shared:

- the action tokenizer (``config.tokenizer.type``), what it is, and its scalar settings;
- the training dataset (repo id, episodes, frames, fps, tasks) and the training settings;
- the model settings, input/output features, how to load and run it, how to train one, citation.

Nothing here touches the network: the YAML header is checked by parsing the rendered card back.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from huggingface_hub import ModelCard, ModelCardData

from lerobot_histat.version import __version__ as histat_version

if TYPE_CHECKING:  # type hints only; keep this module import-light
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

logger = logging.getLogger(__name__)

# One line per tokenizer a policy can be trained with (``--policy.tokenizer.type=...``).
TOKENIZER_DESCRIPTIONS: dict[str, str] = {
    "histat": "HiST-AT, the hierarchical spatiotemporal action tokenizer (two-level vector quantisation "
    "with a Lipschitz-constrained encoder and temporal reconstruction; the paper's method)",
    "lipvq": "LipVQ-VAE: a VQ-VAE whose encoder ends in a Lipschitz-constrained linear layer, with one flat "
    "codebook",
    "vq": "VQ-VAE: a plain vector-quantised autoencoder with one flat codebook",
    "lfq": "LFQ-VAE: lookup-free quantisation (each latent dimension quantised to its sign, MAGVIT-v2)",
    "fast": "FAST: DCT of action chunks, scaled and rounded, then byte-pair encoded (fitted on the dataset)",
    "bin": "uniform per-dimension binning of normalised actions (bin edges fitted on the dataset)",
    "mlp": "a continuous MLP action encoder (no quantisation; ICRT's original action tokens)",
}


@dataclass(frozen=True)
class PolicyCardSpec:
    """What one policy type's card says about itself.

    ``title`` and ``summary`` may use ``{tokenizer}`` and ``{tokenizer_description}``; ``sections`` are
    ``(heading, markdown)`` pairs shown after the model table; ``architecture_fields`` are config
    attributes shown in the model table, in order (missing ones are skipped, so a card never breaks a
    push); ``python_class`` is ``(module, class name)`` for the loading example.
    """

    policy_type: str
    title: str
    summary: str
    architecture_fields: tuple[str, ...]
    python_class: tuple[str, str]
    sections: tuple[tuple[str, str], ...] = ()
    tags: tuple[str, ...] = ()
    citation: str = ""


_TEMPLATE = """---
{{ card_data }}
---

# {{ title }}

{{ summary }}

## Action tokenizer

| | |
| --- | --- |
| Type | `{{ tokenizer_type }}` |
{% for k, v in tokenizer_fields.items() %}| {{ k }} | `{{ v }}` |
{% endfor %}
## Training dataset

- **Repository:** `{{ dataset_repo_id }}`
{% if dataset %}- **Episodes:** {{ dataset.episodes }}
- **Frames:** {{ dataset.frames }}
- **Frame rate:** {{ dataset.fps }} FPS
{% if dataset.tasks %}- **Tasks ({{ dataset.tasks | length }}):** {% for task in dataset.tasks %}"{{ task }}"{% if not loop.last %}, {% endif %}{% endfor %}
{% endif %}{% endif %}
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
{% for heading, body in sections %}
## {{ heading }}

{{ body }}
{% endfor %}
## How to use

```bash
pip install lerobot_policy_icrt_histat   # registers the policy types with LeRobot
lerobot-eval --policy.path={{ repo_id }} --env.type=<maniskill|robosuite> --env.task=<task>
```

```python
from lerobot.policies.factory import make_pre_post_processors
from {{ python_module }} import {{ python_class }}

policy = {{ python_class }}.from_pretrained("{{ repo_id }}")
preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path="{{ repo_id }}")
policy.reset()
action = postprocessor(policy.select_action(preprocessor(observation)))
```

Train your own:

```bash
lerobot-train --policy.type={{ policy_type }} --policy.tokenizer.type={{ tokenizer_type }} \\
  --dataset.repo_id={{ dataset_repo_id }} --policy.repo_id=<hf_user>/<repo>
```
{% if citation %}
## Citation

{{ citation }}
{% endif %}"""


def tokenizer_type_of(config: PreTrainedConfig) -> str:
    """``config.tokenizer.type`` of a plugin policy config."""
    tok = getattr(config, "tokenizer", None)
    if tok is None:
        raise ValueError(
            f"config of type {type(config).__name__} has no 'tokenizer' field; build_model_card is for this "
            "plugin's policies (pass tokenizer_type=... explicitly for anything else)"
        )
    return str(tok.type)


def tokenizer_fields(config: PreTrainedConfig) -> dict[str, Any]:
    """The tokenizer config's own scalar settings (codebook sizes, loss weights, ...)."""
    tok = getattr(config, "tokenizer", None)
    if tok is None:
        return {}
    return {k: v for k, v in vars(tok).items()
            if not k.startswith("_") and isinstance(v, (int, float, str, bool, tuple, list))}


def training_info(cfg: TrainPipelineConfig | None, num_processes: int | None = None) -> dict[str, Any] | None:
    """The training settings worth a line on the card, from a LeRobot ``TrainPipelineConfig``."""
    if cfg is None:
        return None
    from lerobot import __version__ as lerobot_version

    optimizer = getattr(cfg, "optimizer", None)
    info: dict[str, Any] = {"Training steps": cfg.steps, "Batch size (per process)": cfg.batch_size}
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


def _architecture(config: PreTrainedConfig, names: tuple[str, ...]) -> dict[str, Any]:
    return {n: getattr(config, n) for n in names if hasattr(config, n)
            # the camera backbone only matters when the policy has cameras
            and (n != "vision_backbone" or getattr(config, "image_features", None))}


def build_model_card(
    config: PreTrainedConfig,
    dataset_repo_id: str,
    spec: PolicyCardSpec,
    *,
    tokenizer_type: str | None = None,
    cfg: TrainPipelineConfig | None = None,
    dataset_meta: LeRobotDatasetMetadata | None = None,
    license: str | None = None,
    tags: list[str] | None = None,
    num_processes: int | None = None,
) -> ModelCard:
    """The Hub model card of a plugin policy, rendered offline.

    Args:
        config: the policy config (``policy.config``).
        dataset_repo_id: repo id of the training dataset (``cfg.dataset.repo_id``).
        spec: the policy type's :class:`PolicyCardSpec`.
        tokenizer_type: defaults to ``config.tokenizer.type``.
        cfg: LeRobot's train config, for the training table (optional).
        dataset_meta: LeRobot dataset metadata, for episodes/frames/tasks (optional).
        license, tags: Hub metadata (defaults: ``config.license`` or apache-2.0; ``config.tags``).
        num_processes: distributed world size the policy was trained with (optional).
    """
    if not dataset_repo_id:
        raise ValueError("dataset_repo_id is empty; pass the repo id of the dataset the policy was trained on")
    tokenizer_type = tokenizer_type or tokenizer_type_of(config)
    description = TOKENIZER_DESCRIPTIONS.get(tokenizer_type)
    if description is None:
        logger.warning("no description for tokenizer type %r in the model card", tokenizer_type)
        description = "a custom action tokenizer"
    words = {"tokenizer": tokenizer_type, "tokenizer_description": description}
    tags = sorted(
        set(tags or getattr(config, "tags", None) or [])
        | {"robotics", "lerobot", spec.policy_type, "action-tokenizer", f"tokenizer-{tokenizer_type}", *spec.tags}
    )
    card_data = ModelCardData(
        license=license or getattr(config, "license", None) or "apache-2.0",
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=tags,
        model_name=spec.policy_type,
        datasets=[dataset_repo_id],
    )
    card = ModelCard.from_template(
        card_data,
        template_str=_TEMPLATE,
        title=spec.title.format(**words),
        summary=spec.summary.format(**words),
        sections=[(h, body.format(**words)) for h, body in spec.sections],
        citation=spec.citation,
        policy_type=spec.policy_type,
        python_module=spec.python_class[0],
        python_class=spec.python_class[1],
        repo_id=getattr(config, "repo_id", None) or "<hf_user>/<repo>",
        dataset_repo_id=dataset_repo_id,
        tokenizer_type=tokenizer_type,
        tokenizer_fields=tokenizer_fields(config),
        architecture=_architecture(config, spec.architecture_fields),
        training=training_info(cfg, num_processes),
        dataset=dataset_info(dataset_meta),
        input_features=_features(getattr(config, "input_features", None)),
        output_features=_features(getattr(config, "output_features", None)),
    )
    # Local stand-in for ModelCard.validate() (a network call): the header must parse back.
    parsed = ModelCard(str(card))
    if parsed.data.to_dict().get("library_name") != "lerobot":
        raise RuntimeError("model card YAML header did not round-trip; this is a bug in model_card.py")
    return card
