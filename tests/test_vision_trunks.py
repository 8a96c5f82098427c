"""Camera trunks and encoding each distinct frame once: the same outputs, loss and gradients as the naive call."""

from __future__ import annotations

import pytest
import torch
from torch import nn

import lerobot_histat.tokenizers  # noqa: F401  (registers tokenizer choices)
import lerobot_histat.policies.act_histat  # noqa: F401  (registers act_histat)
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot_histat.datasets.synthetic import write_synthetic_dataset
from lerobot_histat.policies.icrt_histat import ICRTHistatConfig
from lerobot_histat.policies.vision_trunks import (
    PlainConvTrunk,
    distinct_frames,
    encode_distinct_frames,
    feature_map,
    make_trunk,
)
from lerobot_histat.tokenizers.base import TokenizerConfig


def _assert_close_to_scale(got, want, name):
    """Equal up to float summation order: errors within 1e-5 of the gradient's own scale."""
    scale = float(want.abs().max()) or 1.0
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5 * scale, msg=name)


def _frames_with_repeats(n_distinct=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(n_distinct, 3, 16, 16, generator=g)
    order = torch.tensor([0, 1, 1, 2, 0, 3, 3, 3, 4, 1])  # 10 frames, 5 distinct
    return base[order], order


def test_distinct_frames_rebuilds_the_batch():
    imgs, _ = _frames_with_repeats()
    first, inverse = distinct_frames(imgs)
    assert first.numel() == 5
    assert torch.equal(imgs[first][inverse], imgs)
    # frames that differ in one value are distinct (exact comparison, not a hash)
    imgs2 = imgs.clone()
    imgs2[2, 0, 0, 0] += 1e-6
    assert distinct_frames(imgs2)[0].numel() == 6


@pytest.mark.parametrize("backbone", ["resnet18", "plain_conv"])
def test_encode_distinct_frames_same_outputs_and_gradients(backbone):
    torch.manual_seed(0)
    net = make_trunk(backbone, 3).train()
    imgs, _ = _frames_with_repeats()
    w = torch.randn(10, 1)

    def grads(dedup):
        net.zero_grad()
        out = encode_distinct_frames(net, imgs, enabled=dedup)
        (out * w).sum().backward()
        return out.detach(), {n: p.grad.clone() for n, p in net.named_parameters()}

    out_naive, g_naive = grads(False)
    out_dedup, g_dedup = grads(True)
    torch.testing.assert_close(out_dedup, out_naive, rtol=1e-5, atol=1e-6)
    for name in g_naive:
        _assert_close_to_scale(g_dedup[name], g_naive[name], name)


def test_batchnorm_in_training_is_not_deduplicated():
    # BatchNorm's output depends on the batch: dropping repeats would change it, so the plain call runs.
    net = make_trunk("resnet18", 3, group_norm=False).train()
    imgs, _ = _frames_with_repeats()
    calls = []
    net.register_forward_hook(lambda m, i, o: calls.append(i[0].shape[0]))
    encode_distinct_frames(net, imgs)
    assert calls == [10]
    net.eval()
    encode_distinct_frames(net, imgs)
    assert calls == [10, 5]


def test_plain_conv_trunk_shapes_and_feature_map():
    net = make_trunk("plain_conv", 4)  # RGB-D
    assert isinstance(net, PlainConvTrunk)
    assert net(torch.rand(2, 4, 64, 64)).shape == (2, 128 * 16)
    fmap, channels = feature_map(net)
    assert fmap(torch.rand(2, 4, 64, 64)).shape == (2, channels, 4, 4)
    with pytest.raises(ValueError, match="vision_backbone.*resnet18.*plain_conv"):
        make_trunk("vit", 3)
    with pytest.raises(TypeError, match="feature map"):
        feature_map(nn.Linear(3, 3))


@pytest.fixture(scope="module")
def cam_ds(tmp_path_factory):
    # Short episodes and a long query window: windows padded at episode starts repeat frames.
    return write_synthetic_dataset(tmp_path_factory.mktemp("vt") / "c", "local/vt_cam", n_tasks=2,
                                   episodes_per_task=2, episode_len=6, state_dim=4, action_dim=3,
                                   camera=(16, 16), seed=5)


@pytest.mark.parametrize("tokens", ["step", "entities"])
def test_policy_loss_and_gradients_equal_with_and_without_dedup(cam_ds, tokens):
    cfg_kw = dict(device="cpu", n_query_steps=5, chunk_size=2, max_prompt_steps=6, d_model=32, n_layers=1,
                  n_heads=2, dropout=0.0, state_hidden_dim=32, image_feature_dim=16, action_proj_hidden_dim=32,
                  head_hidden_dim=32, temporal_ensemble_coeff=None, queries_per_prompt=2, n_action_steps=1,
                  observation_tokens=tokens, tokenizer=TokenizerConfig.get_choice_class("mlp")())
    losses, grads = [], []
    for dedup in (False, True):
        cfg = ICRTHistatConfig(dedup_frames=dedup, **cfg_kw)
        torch.manual_seed(0)
        policy = make_policy(cfg, ds_meta=cam_ds.meta)
        pre, _ = make_pre_post_processors(cfg, dataset_stats=cam_ds.meta.stats)
        wds = LeRobotDataset(cam_ds.repo_id, root=cam_ds.root, delta_timestamps=resolve_delta_timestamps(cfg, cam_ds.meta))
        torch.manual_seed(1)
        batch = pre(torch.utils.data.default_collate([wds[i] for i in (0, 1, 7, 12)]))
        imgs = batch["observation.images.front"].flatten(0, 1)
        assert distinct_frames(imgs)[0].numel() < imgs.shape[0], "the batch must repeat frames for this test"
        policy.train()
        loss, _ = policy.forward(batch)
        loss.backward()
        losses.append(loss.detach())
        grads.append({n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None})
    torch.testing.assert_close(losses[1], losses[0], rtol=1e-5, atol=1e-6)
    assert grads[0].keys() == grads[1].keys()
    for name in grads[0]:
        _assert_close_to_scale(grads[1][name], grads[0][name], name)


@pytest.fixture(scope="module")
def cam_env_ds(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("vt") / "ce", "local/vt_cam_env", n_tasks=2,
                                   episodes_per_task=2, episode_len=8, state_dim=4, action_dim=3,
                                   camera=(16, 16), env_state_dim=6, seed=6)


@pytest.mark.parametrize("policy_type", ["icrt_histat", "act_histat"])
def test_use_env_state_false_reads_only_cameras_and_proprioception(cam_env_ds, policy_type, tmp_path):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class

    env_key = "observation.environment_state"
    assert env_key in cam_env_ds.meta.features
    kw = (dict(device="cpu", n_query_steps=3, chunk_size=2, max_prompt_steps=4, d_model=32, n_layers=1, n_heads=2,
               state_hidden_dim=32, image_feature_dim=16, action_proj_hidden_dim=32, head_hidden_dim=32,
               temporal_ensemble_coeff=None, queries_per_prompt=2, n_action_steps=1)
          if policy_type == "icrt_histat" else
          dict(device="cpu", chunk_size=4, n_action_steps=1, dim_model=32, dim_feedforward=64, n_heads=2,
               n_encoder_layers=1, n_decoder_layers=1, pretrained_backbone_weights=None))
    cfg = PreTrainedConfig.get_choice_class(policy_type)(use_env_state=False,
                                                         tokenizer=TokenizerConfig.get_choice_class("mlp")(), **kw)
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=cam_env_ds.meta)
    assert env_key not in cfg.input_features and "observation.images.front" in cfg.input_features
    pre, _ = make_pre_post_processors(cfg, dataset_stats=cam_env_ds.meta.stats)
    wds = LeRobotDataset(cam_env_ds.repo_id, root=cam_env_ds.root,
                         delta_timestamps=resolve_delta_timestamps(cfg, cam_env_ds.meta))
    items = [wds[i] for i in (0, 5, 11)]
    assert env_key in items[0]  # the dataset still has it; the policy must not read it
    policy.eval()
    torch.manual_seed(2)
    loss_a = policy.forward(pre(torch.utils.data.default_collate(items)))[0]
    for it in items:
        it[env_key] = it[env_key] + 100.0
    torch.manual_seed(2)
    loss_b = policy.forward(pre(torch.utils.data.default_collate(items)))[0]
    torch.testing.assert_close(loss_a, loss_b)
    # Saved and loaded: the checkpoint still leaves it out.
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = get_policy_class(policy_type).from_pretrained(tmp_path / "ckpt")
    assert env_key not in loaded.config.input_features


def _icrt_cam_config(**kw):
    return ICRTHistatConfig(device="cpu", n_query_steps=3, chunk_size=2, max_prompt_steps=4, d_model=32, n_layers=1,
                            n_heads=2, state_hidden_dim=32, image_feature_dim=16, action_proj_hidden_dim=32,
                            head_hidden_dim=32, temporal_ensemble_coeff=None, queries_per_prompt=2, n_action_steps=1,
                            tokenizer=TokenizerConfig.get_choice_class("mlp")(), **kw)


@pytest.mark.parametrize("tokens", ["step", "entities"])
def test_env_state_kept_reads_only_the_named_features(cam_env_ds, tokens, tmp_path):
    """--policy.env_state_kept=[e4]: a camera policy keeps a goal no camera shows, and nothing else of the env
    state; the positions survive save and load."""
    from lerobot_histat.policies.icrt_histat import ICRTHistatPolicy

    env_key = "observation.environment_state"
    cfg = _icrt_cam_config(use_env_state=False, env_state_kept=["e4"], observation_tokens=tokens)
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=cam_env_ds.meta)
    assert cfg.input_features[env_key].shape == (6,) and cfg.env_state_index == [4]
    pre, _ = make_pre_post_processors(cfg, dataset_stats=cam_env_ds.meta.stats)
    wds = LeRobotDataset(cam_env_ds.repo_id, root=cam_env_ds.root,
                         delta_timestamps=resolve_delta_timestamps(cfg, cam_env_ds.meta))
    items = [wds[i] for i in (0, 5, 11)]
    policy.eval()

    def loss(shift: dict[int, float]):
        batch = torch.utils.data.default_collate([{**it, env_key: it[env_key] + torch.tensor(
            [shift.get(i, 0.0) for i in range(6)])} for it in items])
        torch.manual_seed(2)
        return policy.forward(pre(batch))[0]

    base = loss({})
    torch.testing.assert_close(loss({0: 50.0, 1: -3.0, 5: 9.0}), base)  # features not kept: not read
    assert not torch.allclose(loss({4: 5.0}), base)  # the kept one is read
    # A rollout (select_action, as lerobot-eval runs it) takes the env's whole env state, reads the kept part.
    frames = LeRobotDataset(cam_env_ds.repo_id, root=cam_env_ds.root)
    policy.use_prompts(cam_env_ds.root, repo_id=cam_env_ds.repo_id, episodes=[0], preprocessor=pre)

    def rollout(shift: dict[int, float]):
        policy.reset()
        out = []
        for t in range(3):
            obs = {k: v[None] for k, v in frames[t].items() if k.startswith("observation.")}
            obs[env_key] = obs[env_key] + torch.tensor([shift.get(i, 0.0) for i in range(6)])
            out.append(policy.select_action(pre(obs | {"task": [frames[t]["task"]]})))
        return torch.stack(out)

    actions = rollout({})
    assert actions.shape[-1] == 3
    torch.testing.assert_close(rollout({0: 50.0, 5: 9.0}), actions, atol=0, rtol=0)
    assert not torch.allclose(rollout({4: 5.0}), actions)
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = ICRTHistatPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.config.env_state_index == [4] and loaded.model.env_state_index.tolist() == [4]


def test_env_state_kept_errors_name_the_fix(cam_env_ds):
    with pytest.raises(ValueError, match="use_env_state=false"):
        make_policy(_icrt_cam_config(env_state_kept=["e4"]), ds_meta=cam_env_ds.meta)
    with pytest.raises(ValueError, match=r"\['goal_pos'\] match no feature.*'e0'"):
        make_policy(_icrt_cam_config(use_env_state=False, env_state_kept=["goal_pos"]), ds_meta=cam_env_ds.meta)
