"""Unit tests of the icrt_histat policy: loss masking, KV-cache inference, long rollouts, errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

import lerobot_histat.tokenizers  # noqa: F401  (registers tokenizer choices)
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot_histat.datasets.prompt_bank import PromptBank, PromptBankError
from synthetic_data import write_synthetic_dataset
from lerobot_histat.policies.icrt_histat import ICRTHistatConfig, ICRTHistatPolicy
from lerobot_histat.policies.observation_encoder import ObservationShapeError
from lerobot_histat.tokenizers.base import TokenizerConfig


@pytest.fixture(scope="module")
def state_ds(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("pu") / "s", "local/pu_state", n_tasks=3,
                                   episodes_per_task=2, episode_len=(14, 20), state_dim=5, action_dim=3,
                                   camera=None, env_state_dim=2, seed=3)


@pytest.fixture(scope="module")
def cam_ds(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("pu") / "c", "local/pu_cam", n_tasks=2,
                                   episodes_per_task=2, episode_len=8, state_dim=4, action_dim=3,
                                   camera=(16, 16), seed=4)


def _cfg(tok: str = "histat", **kw) -> ICRTHistatConfig:
    base = dict(device="cpu", n_query_steps=4, chunk_size=3, max_prompt_steps=6, max_seq_len=32, d_model=32,
                n_layers=2, n_heads=2, dropout=0.0, state_hidden_dim=32, image_feature_dim=16,
                action_proj_hidden_dim=32, head_hidden_dim=32, temporal_ensemble_coeff=None,
                tokenizer=TokenizerConfig.get_choice_class(tok)())
    if tok == "fast":
        base["tokenizer"] = TokenizerConfig.get_choice_class("fast")(seq_len=3, vocab_size=300)
    base.update(kw)
    return ICRTHistatConfig(**base)


def _policy(ds, cfg):
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    return policy, pre, post


def _batch(ds, cfg, pre, n=3, seed=0):
    wds = LeRobotDataset(ds.repo_id, root=ds.root, delta_timestamps=resolve_delta_timestamps(cfg, ds.meta))
    g = torch.Generator().manual_seed(seed)
    idx = torch.randperm(len(wds), generator=g)[:n].tolist()
    return pre(torch.utils.data.default_collate([wds[i] for i in idx]))


def _obs(frame, pre):
    obs = {k: v for k, v in frame.items() if k.startswith("observation.") and not k.endswith("_is_pad")}
    obs["task"] = frame["task"]
    return pre(obs)


def test_prompt_and_action_positions_get_no_loss(state_ds):
    cfg = _cfg()
    policy, pre, _ = _policy(state_ds, cfg)
    batch = _batch(state_ds, cfg, pre)
    grabbed = {}

    def keep_grad(_mod, _inp, out):
        out.retain_grad()
        grabbed["h"] = out

    hook = policy.decoder.register_forward_hook(keep_grad)
    loss, info = policy.forward(batch)
    hook.remove()
    loss.backward()
    g = grabbed["h"].grad.abs().sum(-1)  # (B, T)
    P = policy._last_layout["prompt_len"]
    assert P == 2 * cfg.max_prompt_steps
    assert torch.all(g[:, :P] == 0), "prompt positions received loss gradient"
    assert torch.all(g[:, P + 1 :: 2] == 0), "query action positions received loss gradient"
    assert torch.all(g[:, P::2].sum(1) > 0), "query observation positions got no gradient"
    # Every named tokenizer loss/metric reaches the logged dict.
    names = set(policy.tokenizer(batch["action"][:, :4], None if cfg.tokenizer.type != "histat" else
                                 torch.rand(batch["action"].shape[0], 4)).losses)
    assert {f"tok_{n}" for n in names} <= set(info) and {"l1_loss", "tokenizer_loss"} <= set(info)
    assert all(isinstance(v, float) for v in info.values())


def test_optim_groups_and_bc_baseline(state_ds):
    # VQ tokenizers are trained by their own losses (detached tokens); mlp/bin/fast only by the policy loss.
    assert _cfg("histat").detach_action_tokens and _cfg("lipvq").detach_action_tokens
    assert not _cfg("mlp").detach_action_tokens and not _cfg("fast").detach_action_tokens
    cfg = _cfg(use_prompt=False)
    policy, pre, _ = _policy(state_ds, cfg)
    groups = policy.get_optim_params()
    assert groups[1]["lr"] == cfg.tokenizer_lr and groups[1]["weight_decay"] == cfg.tokenizer_weight_decay
    n_tok = sum(p.numel() for p in groups[1]["params"])
    assert n_tok == sum(p.numel() for p in policy.tokenizer.parameters() if p.requires_grad) > 0
    assert sum(p.numel() for g in groups for p in g["params"]) == sum(
        p.numel() for p in policy.parameters() if p.requires_grad)
    opt = cfg.get_optimizer_preset().build(groups)
    assert [g["lr"] for g in opt.param_groups] == [cfg.optimizer_lr, cfg.tokenizer_lr]
    # LeRobot's scheduler scales each group's own lr: the tokenizer keeps its ratio to the policy lr.
    cfg.use_scheduler = True
    sched = cfg.get_scheduler_preset().build(opt, num_training_steps=100)
    for _ in range(3):
        opt.step()
        sched.step()
    lrs = [g["lr"] for g in opt.param_groups]
    assert 0 < lrs[0] < cfg.optimizer_lr and lrs[1] / lrs[0] == pytest.approx(cfg.tokenizer_lr / cfg.optimizer_lr)
    cfg.use_scheduler = False
    opt = cfg.get_optimizer_preset().build(groups)
    loss, info = policy.forward(_batch(state_ds, cfg, pre))
    assert info["prompt_steps"] == 0.0 and torch.isfinite(loss)
    loss.backward()
    opt.step()


@pytest.mark.parametrize("tok", ["histat", "fast"])
def test_kv_cache_select_action_equals_full_recompute(state_ds, tok):
    """Step-by-step select_action (KV cache) == one full decoder pass over prompt + query built like training."""
    cfg = _cfg(tok, max_seq_len=64)
    policy, pre, _ = _policy(state_ds, cfg)
    assert policy.tokenizer.is_fitted
    policy.eval()
    frames = LeRobotDataset(state_ds.repo_id, root=state_ds.root)
    start = PromptBank(frames, [], [], seed=0, rank=0).episode_from[1]
    policy.reset()
    obs_list, actions, chunks = [], [], []
    for t in range(5):
        obs = _obs(frames[start + t], pre)
        a = policy.select_action(obs)
        obs_list.append(obs)
        actions.append(a)
        chunks.append(policy.head(policy._last_out))
        torch.testing.assert_close(policy._last_out, policy.recompute_last_output(), atol=1e-5, rtol=0)

    # Independent full recomputation with the training-path building blocks.
    bank = policy._inference_bank()
    prompt = bank.get_episode(bank.episodes_of_task(bank.task_index(obs_list[0]["task"][0]))[0])
    p = policy.normalize(PromptBank.collate([prompt]))
    with torch.no_grad():
        p_obs, p_act, p_valid, _ = policy._prompt_tokens(p)
        q_obs = policy.obs_encoder({k: torch.stack([o[k] for o in obs_list], 1) for k in policy.obs_encoder.keys})
        A = torch.stack(actions, 1)  # executed actions a_0..a_4
        L = policy._chunk_len
        steps = torch.arange(-(L - 1), A.shape[1]).clamp(min=0).float()
        ts = (steps / (prompt.episode_length - 1)).clamp(max=1)[None]
        q_act, _ = policy._tokenize(policy._with_history(A), ts, torch.zeros_like(ts, dtype=torch.bool), A.shape[1])
        x = torch.cat([policy._interleave(p_obs, p_act), policy._interleave(q_obs, q_act)[:, :-1]], 1)
        valid = torch.ones(x.shape[:2], dtype=torch.bool)
        h = policy.decoder(x, policy._positions(valid), valid)
        P = p_obs.shape[1] * 2
        full_chunks = policy.head(h[:, P::2])
    torch.testing.assert_close(torch.stack(chunks, 1)[0], full_chunks[0], atol=1e-5, rtol=0)


def test_long_rollout_drops_oldest_query_steps_keeps_prompt(state_ds):
    cfg = _cfg(max_seq_len=2 * (6 + 4) + 2)  # room for the prompt + 5 query steps
    policy, pre, _ = _policy(state_ds, cfg)
    frames = LeRobotDataset(state_ds.repo_id, root=state_ds.root)
    policy.reset()
    prompt_x = None
    for t in range(14):
        policy.select_action(_obs(frames[t], pre))
        if prompt_x is None:
            P = policy._hist["prompt_len"]
            prompt_x = policy._hist["x"][:, :P].clone()
        assert policy._hist["x"].shape[1] <= cfg.max_seq_len
        assert policy._cache.length == policy._hist["x"].shape[1]
        torch.testing.assert_close(policy._last_out, policy.recompute_last_output(), atol=1e-5, rtol=0)
    assert torch.equal(policy._hist["x"][:, :P], prompt_x)
    assert policy._step == 14 and policy._hist["x"].shape[1] < P + 2 * 14 - 1  # something was dropped


def test_prompt_normalisation_matches_preprocessor(state_ds):
    cfg = _cfg(normalization_mapping={"STATE": "MIN_MAX", "ENV": "MEAN_STD", "ACTION": "MEAN_STD",
                                      "VISUAL": "MEAN_STD"})
    policy, pre, _ = _policy(state_ds, cfg)
    frames = LeRobotDataset(state_ds.repo_id, root=state_ds.root)
    raw = frames[7]
    via_pre = pre({k: raw[k][None] for k in ("observation.state", "observation.environment_state", "action")})
    via_policy = policy.normalize({k: raw[k][None] for k in ("observation.state", "observation.environment_state",
                                                             "action")})
    for k in ("observation.state", "observation.environment_state", "action"):
        torch.testing.assert_close(via_policy[k], via_pre[k], atol=1e-6, rtol=0)
    assert float(via_policy["observation.state"].abs().max()) <= 1.0 + 1e-6  # MIN_MAX really applied


def test_batch_of_envs_with_different_tasks(state_ds):
    cfg = _cfg()
    policy, pre, _ = _policy(state_ds, cfg)
    frames = LeRobotDataset(state_ds.repo_id, root=state_ds.root)
    obs = [_obs(frames[i], pre) for i in (0, 20, 40)]
    batch = {k: torch.cat([o[k] for o in obs]) for k in obs[0] if k.startswith("observation.")}
    batch["task"] = [o["task"][0] for o in obs]
    assert len(set(batch["task"])) > 1
    policy.reset()
    a = policy.select_action(batch)
    assert a.shape == (3, 3)
    prompts = policy._choose_prompts(batch, 3)
    bank = policy._inference_bank()
    assert [bank.task_text[p.task_index] for p in prompts] == batch["task"]


def test_bad_inputs_raise_clear_errors(state_ds, cam_ds):
    # Dataset features that do not match the config.
    cfg = _cfg()
    cfg.input_features = {"observation.state": PolicyFeature(FeatureType.STATE, (9,))}
    with pytest.raises(ValueError, match=r"observation.state.*\(5,\).*\(9,\)"):
        make_policy(cfg, ds_meta=state_ds.meta)
    # Prompt dataset without an episode for the requested task.
    policy, pre, _ = _policy(state_ds, _cfg())
    frames = LeRobotDataset(state_ds.repo_id, root=state_ds.root)
    obs = _obs(frames[0], pre)
    obs["task"] = ["fly to the moon"]
    policy.reset()
    with pytest.raises(PromptBankError, match="no episode for task 'fly to the moon'"):
        policy.select_action(obs)
    # Too long a training sequence for max_seq_len.
    with pytest.raises(ValueError, match="max_seq_len"):
        _cfg(max_prompt_steps=100, max_seq_len=64)
    # An image of the wrong size.
    cfg = _cfg(max_prompt_steps=3, n_query_steps=2, chunk_size=2)
    policy, pre, _ = _policy(cam_ds, cfg)
    cam_frames = LeRobotDataset(cam_ds.repo_id, root=cam_ds.root)
    obs = _obs(cam_frames[0], pre)
    obs["observation.images.front"] = torch.zeros(1, 3, 20, 20)
    policy.reset()
    with pytest.raises(ObservationShapeError, match=r"observation.images.front.*\(3, 20, 20\).*\(3, 16, 16\)"):
        policy.select_action(obs)
    # The camera path itself works (training step with prompt images).
    loss, _ = policy.forward(_batch(cam_ds, cfg, pre, n=2))
    assert torch.isfinite(loss)


def test_save_load_roundtrip_keeps_stats_fit_and_prompt_source(state_ds, tmp_path):
    cfg = _cfg("bin")
    policy, pre, _ = _policy(state_ds, cfg)
    assert policy.tokenizer.is_fitted
    # Fitted on NORMALISED actions (MEAN_STD): bin range is a few std around 0, not the raw range.
    raw = torch.from_numpy(np.stack(state_ds.hf_dataset.with_format("numpy")["action"]))
    norm = policy.normalize({"action": raw})["action"]
    torch.testing.assert_close(policy.tokenizer.action_min, norm.min(0).values, atol=1e-4, rtol=0)
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = ICRTHistatPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.config.prompt_dataset_repo_id == state_ds.repo_id
    assert loaded.config.prompt_dataset_root == str(Path(state_ds.root).resolve())
    assert loaded.tokenizer.is_fitted
    frames = LeRobotDataset(state_ds.repo_id, root=state_ds.root)
    acts = []
    for p in (policy, loaded):
        p.reset()
        acts.append(torch.stack([p.select_action(_obs(frames[t], pre)) for t in range(3)]))
    torch.testing.assert_close(acts[0], acts[1], atol=1e-6, rtol=0)


def test_set_prompt_and_chunk_queue(state_ds):
    """set_prompt(dataset, episode) and set_prompt(raw arrays) give the automatic prompt's actions; the
    chunk queue re-plans every n_action_steps."""
    cfg = _cfg(n_action_steps=2, prompt_episode=3)
    policy, pre, _ = _policy(state_ds, cfg)
    frames = LeRobotDataset(state_ds.repo_id, root=state_ds.root)
    task = frames[PromptBank(frames, [], [], rank=0).episode_from[3]]["task"]
    obs = []
    for t in range(4):
        o = _obs(frames[t], pre)
        o["task"] = [task]
        obs.append(o)

    def rollout():
        policy.reset()
        return torch.stack([policy.select_action(o) for o in obs])

    auto = rollout()
    assert len(policy._action_queue) == 0 and policy._step == 4
    policy.set_prompt(dataset=frames, episode_index=3)
    torch.testing.assert_close(rollout(), auto, atol=1e-6, rtol=0)
    ep = policy._inference_bank().get_episode(3)
    policy.set_prompt(states=ep.data["observation.state"], env_states=ep.data["observation.environment_state"],
                      actions=ep.data["action"], timestamps=ep.timestamps, episode_length=ep.episode_length)
    torch.testing.assert_close(rollout(), auto, atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="environment_state"):
        policy.set_prompt(states=ep.data["observation.state"], actions=ep.data["action"])
    policy.set_prompt(None)
    # Chunk queue: actions 0,1 come from the first chunk, 2,3 from the one predicted at step 2.
    policy.reset()
    chunks = []
    for o in obs:
        policy.select_action(o)
        chunks.append(policy.head(policy._last_out).view(1, cfg.chunk_size, -1))
    torch.testing.assert_close(auto[1], chunks[0][:, 1])
    torch.testing.assert_close(auto[3], chunks[2][:, 1])


def test_observation_encoder_depth_rgbd_and_local_backbone_weights(tmp_path):
    from lerobot_histat.policies.observation_encoder import ObservationEncoder, resnet18_trunk

    torch.manual_seed(0)
    src = resnet18_trunk(3)
    torch.save(src.state_dict(), tmp_path / "r18.pt")
    shapes = {"observation.images.rgb": (3, 16, 16), "observation.images.depth": (1, 16, 16),
              "observation.images.rgbd": (4, 16, 16)}
    enc = ObservationEncoder({"observation.state": 4}, shapes, d_model=32, state_hidden_dim=16,
                             image_feature_dim=8, pretrained_weights=str(tmp_path / "r18.pt"))
    rgb, depth = enc.backbones[0], enc.backbones[1]
    assert torch.equal(rgb.conv1.weight, src.conv1.weight)  # 3-channel camera: all weights loaded
    assert torch.equal(depth.layer1[0].conv1.weight, src.layer1[0].conv1.weight)
    assert depth.conv1.weight.shape[1] == 1 and enc.backbones[2].conv1.weight.shape[1] == 4
    obs = {"observation.state": torch.randn(2, 5, 4), **{k: torch.rand(2, 5, *s) for k, s in shapes.items()}}
    assert enc(obs, lead=2).shape == (2, 5, 32)
    with pytest.raises(FileNotFoundError, match="never downloaded"):
        resnet18_trunk(3, weights_path=str(tmp_path / "missing.pt"))
    obs["observation.images.depth"] = torch.rand(2, 5, 3, 16, 16)
    with pytest.raises(ObservationShapeError, match="depth"):
        enc(obs, lead=2)


def test_mlp_tokenizer_is_trained_through_the_policy_loss(state_ds):
    cfg = _cfg("mlp", use_prompt=False)
    policy, pre, _ = _policy(state_ds, cfg)
    loss, _ = policy.forward(_batch(state_ds, cfg, pre))
    loss.backward()
    # The MLP tokenizer's own loss reads detached embeddings: only the policy loss can reach the encoder.
    assert policy.tokenizer.encoder[0].weight.grad.abs().sum() > 0


@pytest.mark.slow
def test_policy_reads_its_prompt(tmp_path):
    """After a short training run (goal of each task only visible in the prompt), the query L1 with a
    right-task prompt is far below the L1 with another task's prompt. Measured on the 2-core CPU box
    (1200 steps, ~8 min): mlp 0.086 vs 0.442, histat 0.089 vs 0.219."""
    ds = write_synthetic_dataset(tmp_path / "d", "local/learn", n_tasks=4, episodes_per_task=6, episode_len=30,
                                 state_dim=6, action_dim=4, camera=None, seed=0)
    cfg = _cfg("mlp", n_query_steps=8, chunk_size=4, max_prompt_steps=16, max_seq_len=64, d_model=64,
               n_heads=4, head_hidden_dim=256, action_proj_hidden_dim=256, state_hidden_dim=256)
    policy, pre, _ = _policy(ds, cfg)
    wds = LeRobotDataset(ds.repo_id, root=ds.root, delta_timestamps=resolve_delta_timestamps(cfg, ds.meta))
    dl = torch.utils.data.DataLoader(wds, batch_size=16, shuffle=True, drop_last=True,
                                     generator=torch.Generator().manual_seed(0))
    opt = cfg.get_optimizer_preset().build(policy.get_optim_params())
    opt.param_groups[0]["lr"] = 1e-3
    step = 0
    while step < 1200:
        for b in dl:
            loss, _ = policy.forward(pre(b))
            loss.backward()
            opt.step()
            opt.zero_grad()
            step += 1
            if step >= 1200:
                break
    policy.eval()
    right, wrong = [], []
    with torch.no_grad():
        for i, b in enumerate(dl):
            if i == 10:
                break
            b = pre(b)
            right.append(policy.forward(b)[1]["l1_loss"])
            other = dict(b, task_index=(b["task_index"] + 1) % 4, episode_index=torch.full_like(b["episode_index"], -1))
            wrong.append(policy.forward(other)[1]["l1_loss"])
    r, w = sum(right) / len(right), sum(wrong) / len(wrong)
    assert w > 2 * r, f"prompt barely matters: right-task L1 {r:.4f}, wrong-task L1 {w:.4f}"
