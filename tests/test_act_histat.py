"""``act_histat``: LeRobot's ACT with its cVAE encoder replaced by an action tokenizer.

- ``lerobot-train --policy.type=act_histat --policy.tokenizer.type=...`` (the real console script, offline,
  3 steps, tiny model, synthetic state-only dataset): histat, fast and lipvq in the default tier (run
  concurrently: most of each run is interpreter start-up), all seven under ``@pytest.mark.slow``; each
  checkpoint reloads with ``from_pretrained(strict=True)`` and two reloads + the saved processors give
  bit-identical actions on the same observations;
- the design: the latent ACT reads at inference is built from the executed actions exactly as the
  training latent is built from the dataset's past actions (same L1 for the same history), the policy
  loss does not reach a detached VQ tokenizer, fitted tokenizers see normalised actions, the tokenizer
  has its own param group;
- the Hub model card names the policy, the tokenizer and the dataset;
- bad input: another policy type's checkpoint, dataset/observation feature mismatch, a chunk too short
  for FAST, an image of the wrong size, ACT's cVAE options.

The CLI runs and this file's in-process tests take about a minute on 2 cores.
"""

from __future__ import annotations

import json
import subprocess
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import draccus
import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from _integration_common import ALL_TOKENIZERS, LEROBOT_TRAIN, last_checkpoint, run_logged, subprocess_env

REPO_ID = "local/act_histat_it"
DATASET_KW = dict(n_tasks=2, episodes_per_task=2, episode_len=20, state_dim=8, action_dim=7, camera=None,
                  env_state_dim=3, fps=10)
CHUNK = 8
# A tiny ACT (LeRobot's defaults are sized for real training). Option names are ACT's own.
TINY_ACT: dict[str, str] = {
    "chunk_size": str(CHUNK), "n_action_steps": str(CHUNK), "dim_model": "16", "n_heads": "2",
    "dim_feedforward": "32", "n_encoder_layers": "1", "n_decoder_layers": "1", "n_vae_encoder_layers": "1",
    "latent_dim": "8",
}
# FAST's DCT chunk must fit into chunk_size; the other tokenizers embed single actions.
TOKENIZER_ARGS: dict[str, dict[str, str]] = {"fast": {"seq_len": "4"}}
DEFAULT_CLI = ("histat", "fast", "lipvq")  # the real lerobot-train in the default tier; all seven: slow
N_ROLLOUT = CHUNK + 3  # more than one chunk: the second chunk reads a history of executed actions


def train_args(tok: str, dataset_root: Path, output_dir: Path) -> list[str]:
    args = {
        "policy.type": "act_histat", "policy.tokenizer.type": tok, "policy.device": "cpu",
        "policy.push_to_hub": "false", "wandb.enable": "false", "steps": "3", "batch_size": "2",
        "save_freq": "3", "log_freq": "1", "num_workers": "0", "seed": "1000", "env_eval_freq": "0",
        "dataset.repo_id": REPO_ID, "dataset.root": str(dataset_root), "output_dir": str(output_dir),
        "job_name": f"act_{tok}",
    }
    args.update({f"policy.{k}": v for k, v in TINY_ACT.items()})
    args.update({f"policy.tokenizer.{k}": v for k, v in TOKENIZER_ARGS.get(tok, {}).items()})
    return [f"--{k}={v}" for k, v in args.items()]


def tiny_config(tok: str = "histat", **overrides):
    """ACTHistatConfig parsed from the same options the CLI runs get (so they are tested to parse)."""
    from lerobot_histat.policies.act_histat import ACTHistatConfig

    args = [f"--{k}={v}" for k, v in TINY_ACT.items()] + ["--device=cpu", f"--tokenizer.type={tok}"]
    args += [f"--tokenizer.{k}={v}" for k, v in TOKENIZER_ARGS.get(tok, {}).items()]
    args += [f"--{k}={v}" for k, v in overrides.items()]
    return draccus.parse(config_class=ACTHistatConfig, args=args)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from lerobot_histat.datasets.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("act_histat_data") / "ds"
    return write_synthetic_dataset(root, REPO_ID, **DATASET_KW, seed=0)


# The CLI runs each test of this file needs (started together, before the first test asks).
_NEEDS = {"test_model_card_names_policy_tokenizer_and_dataset": "histat", "test_chunk_too_short_for_fast": "refused"}


@pytest.fixture(scope="module")
def cli_runs(request, tmp_path_factory, dataset):
    """name -> Future. Tokenizer names give (output dir, log) of a finished run; ``"refused"`` gives the
    CompletedProcess of a run whose config must be refused. Every run a selected test needs starts at
    once, concurrently (each run is mostly interpreter start-up)."""
    base = tmp_path_factory.mktemp("act_histat_runs")
    pool = ThreadPoolExecutor(max_workers=4)
    runs: dict = {}

    def train(tok: str):
        out = base / tok
        return out, run_logged([str(LEROBOT_TRAIN), *train_args(tok, Path(dataset.root), out)],
                               base / f"{tok}.log", timeout=600)

    def refused():
        # FAST with a DCT chunk (16) longer than the policy's chunk_size (8).
        args = [a for a in train_args("fast", Path(dataset.root), base / "refused")
                if not a.startswith("--policy.tokenizer.seq_len")] + ["--policy.tokenizer.seq_len=16"]
        return subprocess.run([str(LEROBOT_TRAIN), *args], capture_output=True, text=True, timeout=300,
                              env=subprocess_env(), check=False)

    def start(name: str):
        if name not in runs:
            runs[name] = pool.submit(refused) if name == "refused" else pool.submit(train, name)
        return runs[name]

    for item in request.session.items:
        if item.module is request.module:
            params = getattr(item, "callspec", None)
            name = params.params.get("tok") if params and "cli" in item.originalname else _NEEDS.get(item.originalname)
            if name:
                start(name)
    yield start
    pool.shutdown(wait=True)


def load(ckpt: Path):
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_histat.policies.act_histat import ACTHistatPolicy

    policy = ACTHistatPolicy.from_pretrained(ckpt, strict=True)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    return policy, pre, post


def episode_frames(dataset, n: int, episode: int = 0) -> list[dict]:
    """Raw observations of an episode, as lerobot-eval hands them to the pre-processor."""
    start = int(dataset.meta.episodes["dataset_from_index"][episode])
    frames = []
    for i in range(start, start + n):
        item = dataset[i]
        obs = {k: v[None] for k, v in item.items() if k.startswith("observation.")}
        obs["task"] = [item["task"]]
        frames.append(obs)
    return frames


def rollout(policy, pre, post, frames) -> torch.Tensor:
    policy.reset()
    with torch.no_grad():
        return torch.cat([post(policy.select_action(pre(dict(obs)))) for obs in frames])


def _cli_params():
    for tok in ALL_TOKENIZERS:
        yield pytest.param(tok, id=tok, marks=() if tok in DEFAULT_CLI else pytest.mark.slow)


@pytest.mark.parametrize("tok", _cli_params())
def test_lerobot_train_cli_checkpoint_reload(tok, cli_runs, dataset):
    out, log = cli_runs(tok).result()
    # Every loss term reaches LeRobot's training log: ACT's L1 and the tokenizer's terms.
    assert "l1_loss:" in log and "tokenizer_loss:" in log, log[-3000:]
    ckpt = last_checkpoint(out)
    files = {p.name for p in ckpt.iterdir()}
    for name in ("config.json", "model.safetensors", "train_config.json",
                 "policy_preprocessor.json", "policy_postprocessor.json"):
        assert name in files, f"{name} missing from {ckpt}: {sorted(files)}"
    cfg_json = json.loads((ckpt / "config.json").read_text())
    assert cfg_json["type"] == "act_histat" and cfg_json["tokenizer"]["type"] == tok
    assert cfg_json["chunk_size"] == CHUNK and cfg_json["use_vae"] is False

    p1, pre1, post1 = load(ckpt)
    p2, pre2, post2 = load(ckpt)
    saved, state = load_file(str(ckpt / "model.safetensors")), p1.state_dict()
    assert set(saved) <= set(state), sorted(set(saved) - set(state))
    for k, v in saved.items():
        assert torch.equal(state[k].cpu(), v), f"tensor {k} differs after reload"
    assert any(k.startswith("action_encoder.tokenizer.") for k in saved), "no tokenizer tensors saved"
    if p1.tokenizer.requires_fit:
        assert p1.tokenizer.is_fitted, f"{tok}: fitted state was not restored from the checkpoint"

    frames = episode_frames(dataset, N_ROLLOUT)
    a1, a2 = rollout(p1, pre1, post1, frames), rollout(p2, pre2, post2, frames)
    assert a1.shape == (N_ROLLOUT, DATASET_KW["action_dim"]) and torch.isfinite(a1).all()
    assert torch.equal(a1, a2), f"{tok}: two reloads disagree: max |d| {(a1 - a2).abs().max()}"
    assert torch.equal(rollout(p1, pre1, post1, frames), a1), "reset() does not clear the history"


def test_model_card_names_policy_tokenizer_and_dataset(cli_runs, dataset):
    from lerobot_histat.policies.model_card import TOKENIZER_DESCRIPTIONS

    from lerobot.configs.train import TrainPipelineConfig

    out, _ = cli_runs("histat").result()
    ckpt = last_checkpoint(out)
    policy, _, _ = load(ckpt)
    # What LeRobot's push_model_to_hub passes: the train config and the dataset's metadata.
    cfg = TrainPipelineConfig.from_pretrained(ckpt)
    card = policy.generate_model_card(cfg.dataset.repo_id, "act_histat", None, ["my-tag"], cfg=cfg,
                                      dataset_meta=dataset.meta)
    text = str(card)
    assert card.data.to_dict()["datasets"] == [REPO_ID]
    tags = card.data.to_dict()["tags"]
    assert {"act_histat", "tokenizer-histat", "my-tag", "lerobot"} <= set(tags), tags
    assert "# ACT with the histat action tokenizer" in text
    assert TOKENIZER_DESCRIPTIONS["histat"] in text
    assert "--policy.type=act_histat --policy.tokenizer.type=histat" in text
    assert f"`{REPO_ID}`" in text and "**Episodes:** 4" in text and '"reach goal 1"' in text
    assert "from lerobot_histat.policies.act_histat import ACTHistatPolicy" in text
    assert "`chunk_size` | `8`" in text  # the model table shows the config
    assert "| Training steps | 3 |" in text and "| Learning rate | 1e-05 |" in text


# ---------------------------------------------------------------------------------------------------
# The design, in process, on a freshly made policy (LeRobot's make_policy with the dataset's metadata).
# ---------------------------------------------------------------------------------------------------
def _make(dataset, tok: str = "histat", **overrides):
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    cfg = tiny_config(tok, **overrides)
    policy = make_policy(cfg, ds_meta=dataset.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=dataset.meta.stats)
    return policy, pre, post


def _train_batch(dataset, pre, cfg, frame: int, episode: int = 0) -> dict:
    """One pre-processed training sample (batch of 1) at ``frame`` of ``episode``."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(REPO_ID, root=dataset.root,
                        delta_timestamps={"action": [i / dataset.fps for i in cfg.action_delta_indices]})
    item = ds[int(dataset.meta.episodes["dataset_from_index"][episode]) + frame]
    batch = {k: (v[None] if isinstance(v, torch.Tensor) else [v]) for k, v in item.items()}
    return pre(batch)


@pytest.mark.parametrize("frame", [3, 10], ids=["partial-history", "full-history"])
@pytest.mark.parametrize("tok", ["histat", "fast", "mlp"])
def test_inference_latent_equals_training_latent_for_the_same_history(dataset, tok, frame):
    """The chunk ACT predicts at inference after executing the dataset's past actions is exactly the
    chunk the training loss scores for that sample: training and inference read the same latent."""
    policy, pre, _ = _make(dataset, tok)
    policy.eval()
    batch = _train_batch(dataset, pre, policy.config, frame)
    _, info = policy.forward(batch)

    policy.reset()
    past = batch["action"][0, :CHUNK][~batch["action_is_pad"][0, :CHUNK]]
    assert len(past) == min(frame, CHUNK)
    for a in past:
        policy.record_executed_action(a[None])
    obs = {k: v for k, v in batch.items() if k.startswith("observation.")}
    pred = policy.predict_action_chunk(obs)
    target, valid = batch["action"][:, CHUNK:], ~batch["action_is_pad"][:, CHUNK:]
    l1_inference = float((pred - target).abs()[valid].mean())
    assert l1_inference == pytest.approx(info["l1_loss"], rel=1e-5, abs=1e-6)


def test_the_latent_reads_the_executed_actions(dataset):
    """Other executed actions give another chunk (``mlp``: a continuous tokenizer, so even an untrained
    one separates them; an untrained VQ codebook may map every action to one code)."""
    policy, pre, _ = _make(dataset, "mlp")
    batch = _train_batch(dataset, pre, policy.config, frame=10)
    obs = {k: v for k, v in batch.items() if k.startswith("observation.")}
    chunks = []
    for sign in (1, -1):
        policy.reset()
        for a in batch["action"][0, :CHUNK]:
            policy.record_executed_action(sign * a[None])
        chunks.append(policy.predict_action_chunk(obs))
    assert not torch.allclose(chunks[0], chunks[1])


def test_select_action_records_the_executed_actions(dataset):
    policy, pre, _ = _make(dataset, "lipvq")
    frames = episode_frames(dataset, 3)
    policy.reset()
    out = [policy.select_action(pre(dict(f))) for f in frames]
    # After 3 calls the next chunk reads those 3 actions (and 5 masked slots): replaying them by hand
    # into a fresh history gives the same chunk.
    obs = pre(dict(frames[-1]))
    chunk_after = policy.predict_action_chunk(obs)
    policy.reset()
    for a in out:
        policy.record_executed_action(a)
    assert torch.equal(policy.predict_action_chunk(obs), chunk_after)
    with pytest.raises(ValueError, match="batch size changed"):
        policy.record_executed_action(torch.zeros(2, DATASET_KW["action_dim"]))


@pytest.mark.parametrize("detach", [True, False])
def test_policy_loss_reaches_a_vq_tokenizer_only_when_not_detached(dataset, detach):
    """With every tokenizer loss weight at 0 the only gradient into HiST-AT is the policy's L1."""
    zero = {f"tokenizer.{k}": "0" for k in ("lambda_vq", "lambda_spat", "lambda_temp", "lambda_reg")}
    policy, pre, _ = _make(dataset, "histat", detach_action_tokens=str(detach).lower(), **zero)
    policy.train()
    loss, info = policy.forward(_train_batch(dataset, pre, policy.config, frame=10))
    assert info["tokenizer_loss"] == 0.0
    loss.backward()
    grads = [p.grad for p in policy.tokenizer.parameters() if p.grad is not None and p.grad.abs().sum() > 0]
    assert bool(grads) is (not detach), f"detach_action_tokens={detach}: {len(grads)} tokenizer grads"
    assert policy.model.encoder_latent_input_proj.weight.grad.abs().sum() > 0  # z reaches ACT


def test_an_act_that_bypasses_the_latent_hook_is_an_error(dataset):
    """If LeRobot's ACT stopped feeding its latent through ``encoder_latent_input_proj``, the tokenizer
    latent would be silently ignored; the policy must refuse instead (naming the LeRobot internal)."""
    from lerobot_histat.compat import LeRobotCompatError

    policy, pre, _ = _make(dataset, "lipvq")
    obs = pre(dict(episode_frames(dataset, 1)[0]))
    assert policy.predict_action_chunk(obs).shape == (1, CHUNK, DATASET_KW["action_dim"])
    old = policy.model.encoder_latent_input_proj
    policy.model.encoder_latent_input_proj = torch.nn.Linear(old.in_features, old.out_features)  # no hook
    with pytest.raises(LeRobotCompatError, match="encoder_latent_input_proj"):
        policy.predict_action_chunk(obs)


def test_fitted_tokenizer_is_fitted_on_normalised_actions(dataset):
    """``bin`` is fitted when the policy is made from the dataset, on actions normalised like the
    pre-processor does (mean/std), not on raw actions."""
    from lerobot_histat.tokenizers import make_tokenizer

    policy, _, _ = _make(dataset, "bin")
    assert policy.tokenizer.is_fitted
    raw = torch.from_numpy(np.stack(dataset.hf_dataset.with_format("numpy")["action"]))
    stats = dataset.meta.stats["action"]
    normalised = (raw - torch.as_tensor(stats["mean"])) / (torch.as_tensor(stats["std"]) + 1e-8)
    probe = normalised[None, :CHUNK].float()

    def codes_after_fit(actions):
        tok = make_tokenizer(policy.config.tokenizer)
        tok.fit(actions.float())
        return tok(probe).codes

    got = policy.tokenizer(probe).codes
    assert torch.equal(got, codes_after_fit(normalised))
    assert not torch.equal(got, codes_after_fit(raw))  # the check can tell the two apart


def test_tokenizer_has_its_own_param_group(dataset):
    policy, _, _ = _make(dataset, "lipvq", tokenizer_lr="5e-4", tokenizer_weight_decay="0")
    groups = policy.get_optim_params()
    tok_ids = {id(p) for p in policy.tokenizer.parameters()}
    tok_groups = [g for g in groups if any(id(p) in tok_ids for p in g["params"])]
    assert len(tok_groups) == 1 and tok_groups[0]["lr"] == 5e-4 and tok_groups[0]["weight_decay"] == 0
    assert {id(p) for p in tok_groups[0]["params"]} == tok_ids
    seen = [id(p) for g in groups for p in g["params"]]
    assert len(seen) == len(set(seen)) == sum(1 for p in policy.parameters() if p.requires_grad)
    assert tiny_config("lipvq").tokenizer_lr == 1e-3 and tiny_config("lipvq").tokenizer_weight_decay == 1e-4


# LeRobot ACT's own mapping (no ENV entry), written as a user passes it on the command line.
ACT_MAPPING_CLI = '{"VISUAL":"MEAN_STD","STATE":"MEAN_STD","ACTION":"MEAN_STD"}'


def _env_stats(dataset):
    stats = dataset.meta.stats["observation.environment_state"]
    return torch.as_tensor(stats["mean"]).float(), torch.as_tensor(stats["std"]).float()


def test_environment_state_is_normalised_by_the_pre_processor(dataset, tmp_path):
    """``observation.environment_state`` (FeatureType.ENV: object poses on state-only tasks) is mean/std
    normalised by act_histat's pre-processor. LeRobot ACT's mapping has no ENV entry, and LeRobot's
    normaliser passes a type the mapping does not name through raw (project issue 42)."""
    from lerobot.configs import NormalizationMode
    from lerobot.policies.act.configuration_act import ACTConfig

    assert "ENV" not in ACTConfig().normalization_mapping  # the trap this default avoids
    cfg = tiny_config()
    assert cfg.normalization_mapping["ENV"] == NormalizationMode.MEAN_STD
    assert {k: v for k, v in cfg.normalization_mapping.items() if k != "ENV"} == ACTConfig().normalization_mapping
    _, pre, _ = _make(dataset)
    raw = episode_frames(dataset, 1)[0]
    mean, std = _env_stats(dataset)
    assert not torch.allclose(mean, torch.zeros_like(mean), atol=0.1)  # raw and normalised differ here
    got = pre(dict(raw))["observation.environment_state"]
    want = (raw["observation.environment_state"].float() - mean) / (std + 1e-8)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


def test_a_config_with_its_own_mapping_keeps_it_through_save_and_load(dataset, tmp_path):
    """A run (or a checkpoint of an older version, whose config.json names ACT's mapping) that sets its own
    ``normalization_mapping`` keeps it: the default applies only where the config says nothing."""
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_histat.policies.act_histat import ACTHistatPolicy

    policy, pre, post = _make(dataset, normalization_mapping=ACT_MAPPING_CLI)
    assert "ENV" not in policy.config.normalization_mapping
    ckpt = tmp_path / "old_mapping"
    policy.save_pretrained(ckpt)
    pre.save_pretrained(ckpt)
    post.save_pretrained(ckpt)
    assert "ENV" not in json.loads((ckpt / "config.json").read_text())["normalization_mapping"]

    cfg = PreTrainedConfig.from_pretrained(ckpt)
    assert "ENV" not in cfg.normalization_mapping
    loaded = ACTHistatPolicy.from_pretrained(ckpt, strict=True)
    assert "ENV" not in loaded.config.normalization_mapping
    pre2, _ = make_pre_post_processors(loaded.config, pretrained_path=str(ckpt))
    raw = episode_frames(dataset, 1)[0]
    torch.testing.assert_close(pre2(dict(raw))["observation.environment_state"],
                               raw["observation.environment_state"].float())  # left raw, as it was trained

    # a config.json without the field (hand-written) gets the new default
    text = json.loads((ckpt / "config.json").read_text())
    del text["normalization_mapping"]
    (ckpt / "config.json").write_text(json.dumps(text))
    assert "ENV" in PreTrainedConfig.from_pretrained(ckpt).normalization_mapping


# ---------------------------------------------------------------------------------------------------
# Bad input.
# ---------------------------------------------------------------------------------------------------
def test_checkpoint_of_another_policy_type_is_refused(tmp_path):
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    from lerobot_histat.policies.act_histat import ACTHistatPolicy

    cfg = ACTConfig(device="cpu", dim_model=16, n_heads=2, dim_feedforward=32, n_encoder_layers=1,
                    n_decoder_layers=1, n_vae_encoder_layers=1, chunk_size=4, n_action_steps=4)
    cfg.input_features = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(8,)),
                          "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(3,))}
    cfg.output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))}
    ACTPolicy(cfg).save_pretrained(tmp_path / "act")
    with pytest.raises(TypeError) as err:
        ACTHistatPolicy.from_pretrained(tmp_path / "act", strict=True)
    msg = str(err.value)
    assert "act_histat" in msg and "'act'" in msg and "get_policy_class('act')" in msg, msg


def test_feature_mismatch_between_config_dataset_and_observation(dataset):
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_histat.policies.act_histat import ACTHistatPolicy

    # A config (e.g. from a checkpoint) whose state size differs from the dataset's.
    cfg = tiny_config("lipvq")
    cfg.input_features = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(5,)),
                          "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(3,))}
    cfg.output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))}
    with pytest.raises(ValueError, match=r"'observation\.state'.*\(8,\).*\(5,\)"):
        ACTHistatPolicy(cfg, dataset_meta=dataset.meta)

    # An observation that does not match the trained features.
    policy, pre, _ = _make(dataset, "lipvq")
    obs = pre(dict(episode_frames(dataset, 1)[0]))
    with pytest.raises(ValueError, match=r"'observation\.environment_state' has shape \(2,\).*\(3,\)"):
        policy.select_action({**obs, "observation.environment_state": obs["observation.environment_state"][:, :2]})
    with pytest.raises(ValueError, match=r"no 'observation\.state'"):
        policy.select_action({k: v for k, v in obs.items() if k != "observation.state"})


def test_chunk_too_short_for_fast(cli_runs):
    from lerobot_histat.policies.act_histat import ACTHistatConfig
    from lerobot_histat.tokenizers import TokenizerConfig

    fast = TokenizerConfig.get_choice_class("fast")
    with pytest.raises(ValueError, match=r"chunk_size=8 is shorter than the 16 actions.*'fast'.*seq_len"):
        ACTHistatConfig(chunk_size=8, n_action_steps=8, tokenizer=fast(seq_len=16))
    assert ACTHistatConfig(chunk_size=8, n_action_steps=8, tokenizer=fast(seq_len=8)).chunk_size == 8

    # lerobot-train: draccus replaces the exception text, so the reason must be printed before it.
    proc = cli_runs("refused").result()
    assert proc.returncode != 0
    assert "chunk_size=8 is shorter than the 16 actions" in proc.stderr + proc.stdout, proc.stderr[-3000:]
    assert "Training" not in proc.stderr + proc.stdout  # refused before anything started


def test_cvae_options_are_refused():
    from lerobot_histat.policies.act_histat import ACTHistatConfig

    with pytest.raises(ValueError, match="use_vae.*--policy.type=act"):
        ACTHistatConfig(use_vae=True)
    with pytest.raises(ValueError, match="kl_weight"):
        ACTHistatConfig(kl_weight=10.0)


def test_image_of_the_wrong_size():
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_histat.policies.act_histat import ACTHistatPolicy

    cfg = tiny_config("lipvq", pretrained_backbone_weights="null")
    cfg.input_features = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(8,)),
                          "observation.images.front": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 32, 32))}
    cfg.output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))}
    policy = ACTHistatPolicy(cfg)
    good = {"observation.state": torch.zeros(1, 8), "observation.images.front": torch.rand(1, 3, 32, 32)}
    assert policy.select_action(good).shape == (1, 7)
    policy.reset()
    bad = {**good, "observation.images.front": torch.rand(1, 3, 24, 24)}
    with pytest.raises(ValueError, match=r"'observation\.images\.front'.*\(3, 24, 24\).*\(3, 32, 32\).*32x32"):
        policy.select_action(bad)


def test_offline_backbone_download_names_the_option_and_loading_a_checkpoint_downloads_nothing(monkeypatch):
    """ACT's default camera backbone downloads ImageNet weights: offline that is a clear error naming
    --policy.pretrained_backbone_weights=null, and a checkpoint being loaded never downloads them."""
    import urllib.error

    import torchvision
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_histat.policies.act_histat import ACTHistatPolicy

    real = torchvision.models.resnet18
    asked = []

    def offline_resnet18(*args, weights=None, **kwargs):
        asked.append(weights)
        if weights is not None:
            raise urllib.error.URLError("[Errno -3] Temporary failure in name resolution")
        return real(*args, weights=None, **kwargs)

    monkeypatch.setattr(torchvision.models, "resnet18", offline_resnet18)
    cfg = tiny_config("lipvq")
    assert cfg.pretrained_backbone_weights is not None  # ACT's default
    cfg.input_features = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(8,)),
                          "observation.images.front": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 32, 32))}
    cfg.output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))}
    with pytest.raises(RuntimeError, match=r"--policy\.pretrained_backbone_weights=null.*offline|offline.*"
                                           r"--policy\.pretrained_backbone_weights=null"):
        ACTHistatPolicy(cfg)
    assert cfg.pretrained_backbone_weights is not None  # the config is left as it was
    cfg.pretrained_path = "/some/checkpoint"
    asked.clear()
    ACTHistatPolicy(cfg)
    assert asked == [None] and cfg.pretrained_backbone_weights is not None
