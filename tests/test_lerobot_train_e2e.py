"""End to end with LeRobot's real tools: ``lerobot-train --policy.type=icrt_histat`` for each tokenizer.

For every tokenizer LeRobot's training runs (offline, CPU, 3 steps) on a small synthetic multi-task
LeRobotDataset written to a temp dir -- either the real ``lerobot-train`` console script in a subprocess
(``-cli``) or the same ``lerobot.scripts.lerobot_train.train`` in this process (``-inproc``, which
saves the interpreter start-up). Then, in this process:

- the checkpoint (``checkpoints/last/pretrained_model``) holds config, safetensors weights, train
  config and both processors;
- ``ICRTHistatPolicy.from_pretrained(..., strict=True)`` loads it with no missing/unexpected keys, the
  file holds every tensor of the policy's state dict (so fitted FAST/binning state is saved), and
  the processors load with ``make_pre_post_processors(pretrained_path=...)``;
- two independent reloads give bit-identical actions for identical inputs on a NEW episode (not in
  the training data) with a prompt chosen by task text, and a different task's prompt changes them.

Default tier: the CLI for histat, fast and bin, in-process for lipvq, vq, lfq and mlp. The CLI for
all seven is ``@pytest.mark.slow``.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from _integration_common import (
    ALL_TOKENIZERS,
    DATASET_KW,
    LEROBOT_TRAIN,
    cli_args,
    last_checkpoint,
    run_logged,
    train_in_process,
)

CLI_TIER = ("histat", "fast", "bin")  # real console script in the default tier; the rest in-process
TRAIN_REPO = "local/it_e2e"
# select_action calls on the new episode (> chunk_size: several chunks overlap in the temporal ensemble)
N_STEPS_NEW_EPISODE = 6


def _params():
    for tok in ALL_TOKENIZERS:
        if tok in CLI_TIER:
            yield pytest.param(tok, "cli", id=f"{tok}-cli")
        else:
            yield pytest.param(tok, "inproc", id=f"{tok}-inproc")
            yield pytest.param(tok, "cli", marks=pytest.mark.slow, id=f"{tok}-cli")


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    """(train_root, heldout LeRobotDataset). Same seed and more episodes per task: the first 9 episodes of
    the held-out set equal the training set, the last 3 are new episodes of the same three tasks."""
    from lerobot_histat.datasets.synthetic import write_synthetic_dataset

    base = tmp_path_factory.mktemp("e2e_data")
    write_synthetic_dataset(base / "train", TRAIN_REPO, **DATASET_KW, seed=0)
    kw = dict(DATASET_KW, episodes_per_task=DATASET_KW["episodes_per_task"] + 1)
    heldout = write_synthetic_dataset(base / "heldout", "local/it_e2e_heldout", **kw, seed=0)
    return base / "train", heldout


@pytest.fixture(scope="module")
def train_runs(tmp_path_factory):
    """Cache of finished lerobot-train runs: tokenizer -> (output_dir, log text)."""
    return {"base": tmp_path_factory.mktemp("e2e_runs")}


def _train(tok: str, datasets, train_runs, mode: str = "cli") -> tuple[Path, str | None]:
    """Output dir and log (None in-process: LeRobot's init_logging takes over the root logger)."""
    key = (tok, mode)
    if key not in train_runs:
        out = train_runs["base"] / f"{tok}-{mode}"
        args = cli_args(datasets[0], TRAIN_REPO, out, tok)
        try:
            if mode == "cli":
                log = run_logged([str(LEROBOT_TRAIN), *args], train_runs["base"] / f"{tok}.log", timeout=600)
            else:
                train_in_process(args)
                log = None
            train_runs[key] = (out, log)
        except Exception as e:  # noqa: BLE001
            train_runs[key] = e  # a failed run is not retried by the next test that needs it
    if isinstance(train_runs[key], Exception):
        raise train_runs[key]
    return train_runs[key]


def new_episode_frames(heldout, n_steps: int) -> tuple[str, list[dict]]:
    """Raw observations (as lerobot-eval hands them to the preprocessor) of the first new episode."""
    n_train_eps = DATASET_KW["n_tasks"] * DATASET_KW["episodes_per_task"]
    ep = n_train_eps  # first held-out episode index
    start = int(heldout.meta.episodes["dataset_from_index"][ep])
    frames = []
    for i in range(start, start + n_steps):
        item = heldout[i]
        assert int(item["episode_index"]) == ep
        obs = {k: v[None] for k, v in item.items() if k.startswith("observation.")}
        obs["task"] = [item["task"]]
        frames.append(obs)
    return frames[0]["task"][0], frames


def rollout(policy, pre, post, frames: list[dict], task: str | None = None) -> torch.Tensor:
    """Actions (n_steps, action_dim), unnormalised, for ``frames``; ``task`` overrides the task text."""
    policy.reset()
    actions = []
    with torch.no_grad():
        for obs in frames:
            obs = dict(obs)
            if task is not None:
                obs["task"] = [task]
            batch = pre(obs)
            actions.append(post(policy.select_action(batch)))
    return torch.cat(actions)


def load(ckpt: Path):
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_histat.policies.icrt_histat import ICRTHistatPolicy

    policy = ICRTHistatPolicy.from_pretrained(ckpt, strict=True)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    return policy, pre, post


@pytest.mark.parametrize(("tok", "mode"), _params())
def test_lerobot_train_checkpoint_reload_and_prompted_actions(tok, mode, datasets, train_runs):
    out, log = _train(tok, datasets, train_runs, mode)
    if log is not None:
        assert "Effective batch size: 2 x 1 = 2" in log
    ckpt = last_checkpoint(out)
    assert json.loads((ckpt.parent / "training_state" / "training_step.json").read_text())["step"] == 3

    # --- what lerobot-train wrote ---------------------------------------------------------------
    files = {p.name for p in ckpt.iterdir()}
    for name in ("config.json", "model.safetensors", "train_config.json",
                 "policy_preprocessor.json", "policy_postprocessor.json"):
        assert name in files, f"{name} missing from {ckpt}: {sorted(files)}"
    assert any(f.startswith("policy_preprocessor_step_") and f.endswith(".safetensors") for f in files), files
    cfg_json = json.loads((ckpt / "config.json").read_text())
    assert cfg_json["type"] == "icrt_histat"
    assert cfg_json["tokenizer"]["type"] == tok
    train_json = json.loads((ckpt / "train_config.json").read_text())
    assert train_json["dataset"]["repo_id"] == TRAIN_REPO and train_json["steps"] == 3

    # --- reload: strict, complete state -------------------------------------------------------
    p1, pre1, post1 = load(ckpt)
    p2, pre2, post2 = load(ckpt)
    assert p1.config.tokenizer.type == tok
    saved = load_file(str(ckpt / "model.safetensors"))
    state = p1.state_dict()
    # save_model drops tensors shared with another key; every saved tensor must match the module's.
    assert set(saved) <= set(state), sorted(set(saved) - set(state))
    for k, v in saved.items():
        assert torch.equal(state[k].cpu(), v), f"tensor {k} differs after reload"
    tokenizer = p1.tokenizer if hasattr(p1, "tokenizer") else p1.model.tokenizer
    if tokenizer.requires_fit:
        assert tokenizer.is_fitted, f"{tok}: fitted state was not restored from the checkpoint"
        tok_keys = [k for k in saved if "tokenizer" in k]
        assert tok_keys, f"{tok}: no tokenizer tensors in model.safetensors"

    # --- a new episode with a prompt ------------------------------------------------------------
    task, frames = new_episode_frames(datasets[1], N_STEPS_NEW_EPISODE)
    a1 = rollout(p1, pre1, post1, frames)
    a2 = rollout(p2, pre2, post2, frames)
    action_dim = DATASET_KW["action_dim"]
    assert a1.shape == (N_STEPS_NEW_EPISODE, action_dim)
    assert torch.isfinite(a1).all()
    assert torch.equal(a1, a2), (
        f"{tok}: two reloads of one checkpoint disagree: max |d| {(a1 - a2).abs().max()}"
    )
    # Running the same reload again after reset() repeats itself (no state leaks across episodes).
    assert torch.equal(rollout(p1, pre1, post1, frames), a1)
    # The prompt is part of the input: another task's demonstration changes the actions.
    other_task = next(t for t in datasets[1].meta.tasks.index if t != task)
    a_other = rollout(p1, pre1, post1, frames, task=other_task)
    assert not torch.equal(a_other, a1), f"{tok}: actions do not depend on the prompt"


# ---------------------------------------------------------------------------------------------------
# Bad input, at the level users meet it: a checkpoint, LeRobot's factory, the real processors.
# ---------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def histat_ckpt(datasets, train_runs) -> Path:
    return last_checkpoint(_train("histat", datasets, train_runs)[0])


def test_checkpoint_of_another_policy_type_is_refused(tmp_path):
    """A LeRobot ACT checkpoint handed to ICRTHistatPolicy.from_pretrained: a clear error, not a crash
    deep inside the constructor."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    from lerobot_histat.policies.icrt_histat import ICRTHistatPolicy

    cfg = ACTConfig(device="cpu", dim_model=16, n_heads=2, dim_feedforward=32, n_encoder_layers=1,
                    n_decoder_layers=1, n_vae_encoder_layers=1, chunk_size=4, n_action_steps=4)
    cfg.input_features = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(8,)),
                          "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(4,))}
    cfg.output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))}
    ACTPolicy(cfg).save_pretrained(tmp_path / "act")
    before = sorted(p.name for p in (tmp_path / "act").iterdir())

    with pytest.raises((ValueError, TypeError)) as err:
        ICRTHistatPolicy.from_pretrained(tmp_path / "act")
    msg = str(err.value)
    assert "icrt_histat" in msg and "act" in msg, f"error does not name both policy types: {msg!r}"
    assert sorted(p.name for p in (tmp_path / "act").iterdir()) == before  # nothing touched


def test_dataset_features_that_do_not_match_the_checkpoint(tmp_path, histat_ckpt):
    """Fine-tuning a checkpoint on a dataset with another state size (what make_policy does for
    ``lerobot-train --policy.path=... --dataset.root=...``) names the feature and both shapes."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    from lerobot_histat.datasets.synthetic import write_synthetic_dataset

    write_synthetic_dataset(tmp_path / "ds6", "local/state6", n_tasks=1, episodes_per_task=2, episode_len=5,
                            state_dim=6, action_dim=7, camera=(32, 32))
    meta = LeRobotDatasetMetadata("local/state6", root=tmp_path / "ds6")
    cfg = PreTrainedConfig.from_pretrained(histat_ckpt)
    cfg.pretrained_path = histat_ckpt
    shapes = r"observation\.state.*\(6,\).*\(8,\)|observation\.state.*\(8,\).*\(6,\)"
    with pytest.raises(ValueError, match=shapes):
        make_policy(cfg, ds_meta=meta)


def test_prompt_for_a_task_the_prompt_dataset_lacks(datasets, histat_ckpt):
    from lerobot_histat.datasets.prompt_bank import PromptBankError

    policy, pre, post = load(histat_ckpt)
    _, frames = new_episode_frames(datasets[1], 1)
    with pytest.raises(PromptBankError) as err:
        rollout(policy, pre, post, frames, task="open the fridge")
    msg = str(err.value)
    assert "open the fridge" in msg and "reach goal 0" in msg, msg  # names the task and the known ones
    # Forcing an episode of another task is refused too.
    policy.config.prompt_episode = 1  # episode 1 is task 1 (episodes are task-interleaved)
    with pytest.raises(PromptBankError, match="prompt_episode"):
        rollout(policy, pre, post, frames, task="reach goal 0")


def test_image_of_the_wrong_size(datasets, histat_ckpt):
    import torch.nn.functional as F  # noqa: N812

    policy, pre, post = load(histat_ckpt)
    _, frames = new_episode_frames(datasets[1], 1)
    obs = dict(frames[0])
    obs["observation.images.front"] = F.interpolate(obs["observation.images.front"], size=(16, 16))
    with pytest.raises(ValueError) as err:
        rollout(policy, pre, post, [obs])
    msg = str(err.value)
    assert "observation.images.front" in msg and "32" in msg and "16" in msg, msg
