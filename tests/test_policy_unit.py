"""Unit tests of the icrt_histat policy: loss masking, the data path, rollouts vs training windows, errors."""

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
from lerobot_histat.datasets.prompt_bank import PromptBank, PromptBankError, PromptEpisode
from lerobot_histat.policies.icrt_histat import (
    ICRTHistatConfig,
    ICRTHistatPolicy,
    ObservationMismatchError,
    find_context_step,
    use_prompts,
)
from lerobot_histat.policies.icrt_histat.processor_icrt_histat import find_prompt_normalizer
from lerobot_histat.policies.icrt_histat.modeling_icrt_histat import interleave
from lerobot_histat.policies.observation_encoder import ObservationShapeError
from lerobot_histat.tokenizers.base import TokenizerConfig
from lerobot_histat.datasets.synthetic import write_synthetic_dataset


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
                queries_per_prompt=2, n_action_steps=1, tokenizer=TokenizerConfig.get_choice_class(tok)())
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


def _normalised_actions(pre, ds, rows):
    """Dataset actions of ``rows`` normalised by the pre-processor (it needs their observations too)."""
    cols = ds.hf_dataset.with_format("torch")[list(rows)]
    raw = {k: cols[k] for k in ("observation.state", "observation.environment_state", "action") if k in cols}
    return pre(raw)["action"]


def _obs(frame, pre):
    obs = {k: v[None] for k, v in frame.items() if k.startswith("observation.") and not k.endswith("_is_pad")}
    obs["task"] = [frame["task"]]
    return pre(obs)


def test_prompt_and_action_positions_get_no_loss(state_ds):
    cfg = _cfg()
    policy, pre, _ = _policy(state_ds, cfg)
    batch = _batch(state_ds, cfg, pre, n=4)
    outputs = []

    def keep_grad(_mod, _inp, out):
        out.retain_grad()
        outputs.append(out)

    hook = policy.model.decoder.register_forward_hook(keep_grad)
    loss, info = policy.forward(batch)
    hook.remove()
    loss.backward()
    prompt_out, query_out = outputs  # the shared prompt is encoded once, then the queries read its cache
    assert prompt_out.shape[0] == batch["prompt.action"].shape[0] < query_out.shape[0] == 4
    assert prompt_out.grad is None or torch.all(prompt_out.grad == 0), "prompt positions received loss gradient"
    g = query_out.grad.abs().sum(-1)  # (B, 2N - 1): o_1, a_1, ..., o_N
    assert g.shape[1] == 2 * cfg.n_query_steps - 1
    assert torch.all(g[:, 1::2] == 0), "query action positions received loss gradient"
    assert torch.all(g[:, -1] > 0), "the last query observation (never padded) got no gradient"
    # The prompt is read: its tokens get gradient through the queries' attention.
    assert policy.model.obs_encoder.fuse[0].weight.grad.abs().sum() > 0
    # Every named tokenizer loss/metric reaches the logged dict.
    names = set(policy.model.tokenizer(batch["action"][:, :4], torch.rand(batch["action"].shape[0], 4)).losses)
    assert {f"tok_{n}" for n in names} <= set(info) and {"l1_loss", "tokenizer_loss"} <= set(info)
    assert all(isinstance(v, float) for v in info.values())


def test_training_batch_data_path(state_ds):
    """The pre-processor adds shared prompts of the same task (never the query's own episode), the
    episode progress of every action, and normalises the prompt like the query."""
    cfg = _cfg(queries_per_prompt=3)
    policy, pre, _ = _policy(state_ds, cfg)
    wds = LeRobotDataset(state_ds.repo_id, root=state_ds.root,
                         delta_timestamps=resolve_delta_timestamps(cfg, state_ds.meta))
    raw = torch.utils.data.default_collate([wds[i] for i in range(0, len(wds), 5)])
    batch = pre(raw)
    B, G = len(raw["index"]), batch["prompt.action"].shape[0]
    assert G < B  # shared
    idx = batch["prompt_index"]
    assert torch.equal(batch["prompt.task_index"][idx], raw["task_index"])
    assert not torch.any(batch["prompt.episode_index"][idx] == raw["episode_index"])
    # Action timestamps: frame / (episode length - 1) for every offset of the window, clamped to the episode.
    meta = state_ds.meta.episodes
    length = torch.tensor([meta["length"][int(e)] for e in raw["episode_index"]])
    frame = raw["index"] - torch.tensor([meta["dataset_from_index"][int(e)] for e in raw["episode_index"]])
    f = (frame[:, None] + torch.tensor(cfg.action_delta_indices)[None]).clamp(min=0)
    f = torch.minimum(f, (length - 1)[:, None])
    torch.testing.assert_close(batch["action_timestamps"], f.float() / (length - 1)[:, None].float())
    # The prompt of query 0 is the dataset episode's frames, normalised exactly as the query is.
    keys = ["observation.state", "observation.environment_state"]
    bank = PromptBank(LeRobotDataset(state_ds.repo_id, root=state_ds.root), keys, [],
                      max_prompt_steps=cfg.max_prompt_steps, seed=0, rank=0)
    ep = bank.get_episode(int(batch["prompt.episode_index"][idx[0]]))
    raw_frames = {k: ep.data[k][None] for k in [*keys, "action"]}
    plain = pre(raw_frames)
    n = ep.n_steps
    torch.testing.assert_close(batch["prompt.observation.state"][idx[0], :n], plain["observation.state"][0])
    torch.testing.assert_close(batch["prompt.action"][idx[0], :n], plain["action"][0])
    assert not torch.allclose(batch["prompt.action"][idx[0], :n], ep.data["action"])  # really normalised


def test_optim_groups_and_bc_baseline(state_ds):
    # VQ tokenizers are trained by their own losses (detached tokens); mlp/bin/fast only by the policy loss.
    assert _cfg("histat").detach_action_tokens and _cfg("lipvq").detach_action_tokens
    assert not _cfg("mlp").detach_action_tokens and not _cfg("fast").detach_action_tokens
    cfg = _cfg(use_prompt=False)
    policy, pre, _ = _policy(state_ds, cfg)
    decay, no_decay, tok = policy.get_optim_params()
    assert tok["lr"] == cfg.tokenizer_lr and tok["weight_decay"] == cfg.tokenizer_weight_decay
    assert no_decay["weight_decay"] == 0.0 and all(p.ndim == 1 for p in no_decay["params"])
    norms = {id(p) for n, p in policy.named_parameters() if "norm" in n}
    assert norms and norms <= {id(p) for p in no_decay["params"]}  # no weight decay on norm weights
    n_tok = sum(p.numel() for p in tok["params"])
    assert n_tok == sum(p.numel() for p in policy.model.tokenizer.parameters() if p.requires_grad) > 0
    groups = [decay, no_decay, tok]
    assert sum(p.numel() for g in groups for p in g["params"]) == sum(
        p.numel() for p in policy.parameters() if p.requires_grad)
    opt = cfg.get_optimizer_preset().build(groups)
    assert [g["lr"] for g in opt.param_groups] == [cfg.optimizer_lr, cfg.optimizer_lr, cfg.tokenizer_lr]
    # LeRobot's scheduler scales each group's own lr: the tokenizer keeps its ratio to the policy lr.
    cfg.use_scheduler = True
    sched = cfg.get_scheduler_preset().build(opt, num_training_steps=100)
    for _ in range(3):
        opt.step()
        sched.step()
    lrs = [g["lr"] for g in opt.param_groups]
    assert 0 < lrs[0] < cfg.optimizer_lr and lrs[2] / lrs[0] == pytest.approx(cfg.tokenizer_lr / cfg.optimizer_lr)
    cfg.use_scheduler = False
    opt = cfg.get_optimizer_preset().build(groups)
    batch = _batch(state_ds, cfg, pre)
    assert not any(k.startswith("prompt") for k in batch)  # BC-Transformer: no prompt in the data path
    loss, info = policy.forward(batch)
    assert info["prompt_steps"] == 0.0 and torch.isfinite(loss)
    loss.backward()
    opt.step()


def _rollout(policy, pre, frames, starts):
    """select_action over frames; returns (actions, per-step (kept steps, chunk recomputed statelessly))."""
    policy.reset()
    obs_seq, actions, checks = [], [], []
    for t, f in enumerate(frames):
        obs = _obs(f, pre)
        a = policy.select_action(obs)
        obs_seq.append(obs)
        actions.append(a)
        steps = policy.context.steps
        assert steps == min(t + 1, starts[t])
        window = {k: torch.stack([o[k] for o in obs_seq[t + 1 - steps:]], 1)
                  for k in obs if k.startswith("observation.")}
        batch = {**{k: v for k, v in obs.items() if not k.startswith("observation.")}, **window}
        if steps > 1:
            batch["action"] = torch.stack(actions[t + 1 - steps: t], 1)
        checks.append(policy.predict_action_chunk(batch)[:, 0])
    return torch.cat(actions), torch.cat(checks)


@pytest.mark.parametrize("tok, tokens", [("histat", "step"), ("fast", "step"), ("histat", "entities"),
                                         ("fast", "entities")])
def test_rollout_context_matches_training_windows(state_ds, tok, tokens):
    """Step-by-step select_action (KV cache, sliding window of n_query_steps) == a full recomputation of the
    same window as training builds it (prompt + the last steps), at every step -- also after the window
    slid. The history then never exceeds what training windows hold. With one token per step and with a set
    of observation tokens per step."""
    cfg = _cfg(tok, n_query_steps=4, observation_tokens=tokens, max_seq_len=None)
    policy, pre, _ = _policy(state_ds, cfg)
    assert policy.model.tokenizer.is_fitted
    policy.eval()
    frames = LeRobotDataset(state_ds.repo_id, root=state_ds.root)
    start = int(state_ds.meta.episodes["dataset_from_index"][1])
    n = 9
    # Window rule (RolloutContext): grows to 4 steps, then drops the oldest 2 before the next step.
    kept = [1, 2, 3, 4, 3, 4, 3, 4, 3]
    actions, recomputed = _rollout(policy, pre, [frames[start + t] for t in range(n)], kept)
    if tok == "histat":  # per-action tokens: the stateless path rebuilds exactly the same tokens
        torch.testing.assert_close(actions, recomputed, atol=1e-5, rtol=0)
    else:  # chunk tokens: exact until a window cut hides actions older than the window
        torch.testing.assert_close(actions[:4], recomputed[:4], atol=1e-5, rtol=0)
    S = policy.model.tokens_per_step
    assert S == (2 if tokens == "step" else 4)  # entities: e0, e1, the robot, then the action
    assert policy.context.query.shape[1] <= S * cfg.n_query_steps - 1


@pytest.mark.parametrize("tokens", ["step", "entities"])
def test_rollout_equals_training_forward_on_the_same_window(state_ds, tokens):
    """What a rollout computes at frame t (stateless path, same prompt, the dataset's own actions) equals
    forward()'s prediction for the training window that ends at t (its leading pad masked)."""
    cfg = _cfg(n_query_steps=4, queries_per_prompt=1, observation_tokens=tokens, max_seq_len=None)
    policy, pre, _ = _policy(state_ds, cfg)
    policy.eval()
    frames = LeRobotDataset(state_ds.repo_id, root=state_ds.root)
    start = int(state_ds.meta.episodes["dataset_from_index"][2])
    wds = LeRobotDataset(state_ds.repo_id, root=state_ds.root,
                         delta_timestamps=resolve_delta_timestamps(cfg, state_ds.meta))
    batch = pre(torch.utils.data.default_collate([wds[start + 2]]))  # window: pad, frames 0, 1, 2
    assert batch["observation.state_is_pad"][0].tolist() == [True, False, False, False]
    outputs = []
    hook = policy.model.head.register_forward_hook(lambda _m, _i, out: outputs.append(out))
    with torch.no_grad():
        policy.forward(batch)
    hook.remove()
    trained = outputs[0].unflatten(-1, (cfg.chunk_size, -1))[0, -1]  # (C, A) at the window's last step
    # The same prompt episode, as an inference library of one.
    use_prompts(pre, dataset=frames, episodes=[int(batch["prompt.episode_index"][batch["prompt_index"][0]])])
    steps = [pre({k: v[None] for k, v in frames[start + s].items() if k.startswith("observation.")}
                 | {"task": [frames[start]["task"]]}) for s in range(3)]
    window = {k: torch.stack([o[k][0] for o in steps])[None] for k in ("observation.state",
                                                                        "observation.environment_state")}
    actions = _normalised_actions(pre, state_ds, range(start, start + 2))[None]
    live = policy.predict_action_chunk({**steps[-1], **window, "action": actions})[0]
    torch.testing.assert_close(live, trained, atol=1e-5, rtol=0)


@pytest.mark.parametrize("tokens", ["step", "entities"])
def test_long_rollout_keeps_prompt_and_bounded_window(state_ds, tokens):
    cfg = _cfg(n_query_steps=3, observation_tokens=tokens, max_seq_len=None)
    policy, pre, _ = _policy(state_ds, cfg)
    frames = LeRobotDataset(state_ds.repo_id, root=state_ds.root)
    policy.reset()
    prompt_k = None
    for t in range(14):
        policy.select_action(_obs(frames[t], pre))
        ctx = policy.context
        P = ctx.cache.length - ctx.query.shape[1]
        if prompt_k is None:
            prompt_k = ctx.cache.k[0][:, :, :P].clone()
        S = policy.model.tokens_per_step
        assert ctx.query.shape[1] <= S * cfg.n_query_steps - 1 and ctx.steps <= cfg.n_query_steps
        torch.testing.assert_close(ctx.cache.k[0][:, :, :P], prompt_k)  # the prompt is never re-encoded


def test_batch_of_envs_with_different_tasks(state_ds):
    cfg = _cfg()
    policy, pre, _ = _policy(state_ds, cfg)
    frames = LeRobotDataset(state_ds.repo_id, root=state_ds.root)
    obs = [_obs(frames[i], pre) for i in (0, 20, 40)]
    batch = {k: torch.cat([o[k] for o in obs]) for k in obs[0] if k.startswith("observation.")}
    batch.update({k: v for k, v in obs[0].items() if k.startswith("prompt.")})
    batch["task"] = [o["task"][0] for o in obs]
    assert len(set(batch["task"])) > 1
    policy.reset()
    a = policy.select_action(batch)
    assert a.shape == (3, 3)
    rows = policy.choose_prompts(batch, 3)
    assert [batch["prompt.task"][r] for r in rows] == batch["task"]


def test_bad_inputs_raise_clear_errors(state_ds, cam_ds):
    # Dataset features that do not match the config.
    cfg = _cfg()
    cfg.input_features = {"observation.state": PolicyFeature(FeatureType.STATE, (9,))}
    with pytest.raises(ValueError, match=r"observation.state.*\(5,\).*\(9,\)"):
        make_policy(cfg, ds_meta=state_ds.meta)
    # A task the prompt library does not hold.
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
    # Observations of another env: the pre-processor names the feature, both shapes and the fix.
    raw = {k: v[None] for k, v in frames[0].items() if k.startswith("observation.")}
    with pytest.raises(ObservationMismatchError, match=r"observation.state.*\(7,\).*\(5,\).*env"):
        pre({**raw, "observation.state": torch.zeros(1, 7), "task": [frames[0]["task"]]})
    with pytest.raises(ObservationMismatchError, match=r"observation.environment_state.*trained on"):
        pre({"observation.state": raw["observation.state"], "task": [frames[0]["task"]]})
    with pytest.raises(ObservationMismatchError, match=r"observation.images.wrist.*never saw"):
        pre({**raw, "observation.images.wrist": torch.zeros(1, 3, 8, 8), "task": [frames[0]["task"]]})
    # An image of the wrong size: caught before normalisation, and by the policy for a hand-made batch.
    cfg = _cfg(max_prompt_steps=3, n_query_steps=2, chunk_size=2)
    policy, pre, _ = _policy(cam_ds, cfg)
    cam_frames = LeRobotDataset(cam_ds.repo_id, root=cam_ds.root)
    raw = {k: v[None] for k, v in cam_frames[0].items() if k.startswith("observation.")}
    raw["observation.images.front"] = torch.zeros(1, 3, 20, 20)
    with pytest.raises(ObservationMismatchError, match=r"observation.images.front.*\(3, 20, 20\).*\(3, 16, 16\)"):
        pre({**raw, "task": [cam_frames[0]["task"]]})
    obs = _obs(cam_frames[0], pre)
    obs["observation.images.front"] = torch.zeros(1, 3, 20, 20)
    policy.reset()
    with pytest.raises(ObservationShapeError, match=r"observation.images.front.*\(3, 20, 20\).*\(3, 16, 16\)"):
        policy.select_action(obs)
    # The camera path itself works (training step with prompt images).
    loss, _ = policy.forward(_batch(cam_ds, cfg, pre, n=2))
    assert torch.isfinite(loss)
    # A batch that skipped the pre-processor: the error says what is missing.
    with pytest.raises(ValueError, match="pre-processor"):
        policy.forward({k: v for k, v in _batch(cam_ds, cfg, pre, n=2).items() if not k.startswith("prompt")})


def test_save_load_roundtrip_keeps_fit_and_prompt_library(state_ds, tmp_path):
    cfg = _cfg("bin")
    policy, pre, post = _policy(state_ds, cfg)
    tok = policy.model.tokenizer
    assert tok.is_fitted
    # Fitted on NORMALISED actions (as the pre-processor gives them): bin range is a few std around 0.
    norm = _normalised_actions(pre, state_ds, range(len(state_ds)))
    torch.testing.assert_close(tok.action_min, norm.min(0).values, atol=1e-4, rtol=0)
    assert not any(k.startswith("stats_") for k in policy.state_dict())  # statistics live in the processors
    policy.save_pretrained(tmp_path / "ckpt")
    pre.save_pretrained(tmp_path / "ckpt")
    post.save_pretrained(tmp_path / "ckpt")
    loaded = ICRTHistatPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.config.prompt_dataset_repo_id == state_ds.repo_id
    assert loaded.model.tokenizer.is_fitted
    pre2, post2 = make_pre_post_processors(loaded.config, pretrained_path=str(tmp_path / "ckpt"))
    frames = LeRobotDataset(state_ds.repo_id, root=state_ds.root)
    # The checkpoint carries its prompts: it evaluates with the training dataset gone.
    find_context_step(pre2).root = str(tmp_path / "nowhere")
    acts = []
    for p, pp in ((policy, pre), (loaded, pre2)):
        p.reset()
        acts.append(torch.stack([p.select_action(_obs(frames[t], pp)) for t in range(3)]))
    torch.testing.assert_close(acts[0], acts[1], atol=1e-6, rtol=0)


def test_saving_the_preprocessor_reads_no_dataset_and_a_new_library_is_normalised_again(state_ds, tmp_path,
                                                                                        monkeypatch):
    """The factory builds the prompt library of a training pipeline; get_config/state_dict/save only write it.
    The prompt normaliser's cache follows the library's version, not object identity."""
    import lerobot.datasets.lerobot_dataset as lerobot_dataset

    _, pre, _ = _policy(state_ds, _cfg("mlp"))
    step = find_context_step(pre)
    frame = LeRobotDataset(state_ds.repo_id, root=state_ds.root)[0]
    first = _obs(frame, pre)["prompt.action"].clone()

    def no_dataset(*a, **k):
        raise AssertionError("saving the pre-processor opened a dataset")

    monkeypatch.setattr(lerobot_dataset, "LeRobotDataset", no_dataset)
    monkeypatch.setattr(PromptBank, "from_repo", no_dataset)
    pre.save_pretrained(tmp_path / "ckpt")
    assert (tmp_path / "ckpt").is_dir() and step.state_dict()["prompt.action"].shape[0] == len(step.library_tasks)
    torch.testing.assert_close(_obs(frame, pre)["prompt.action"], first)  # same library: cached result

    bank = step.bank()  # already open: no dataset is read
    other = [bank.get_episode(e) for e in sorted(bank.episode_len)[-2:]]
    use_prompts(pre, prompts=other, tasks=[bank.task_text[p.task_index] for p in other])
    again = _obs(frame, pre)["prompt.action"]
    want = find_prompt_normalizer(pre).normalize_prompts(
        {"prompt.action": torch.nn.utils.rnn.pad_sequence([p.data["action"] for p in other], batch_first=True)})
    torch.testing.assert_close(again[:, : want["prompt.action"].shape[1]], want["prompt.action"])


def test_old_checkpoint_layout_gives_a_clear_error(state_ds, tmp_path):
    from safetensors.torch import save_file

    policy, _, _ = _policy(state_ds, _cfg())
    policy.save_pretrained(tmp_path / "old")
    save_file({"stats_action_mean": torch.zeros(3), "decoder.norm.weight": torch.ones(32)},
              str(tmp_path / "old" / "model.safetensors"))
    with pytest.raises(ValueError, match="lerobot-histat 0.1.*retrain"):
        ICRTHistatPolicy.from_pretrained(tmp_path / "old")


def test_use_prompts_and_chunk_queue(state_ds):
    """use_prompts(dataset, episode) and use_prompts(raw demonstration) give the automatic prompt's actions;
    the chunk queue re-plans every n_action_steps."""
    cfg = _cfg(n_action_steps=2, prompt_episode=3)
    policy, pre, _ = _policy(state_ds, cfg)
    frames = LeRobotDataset(state_ds.repo_id, root=state_ds.root)
    start3 = int(state_ds.meta.episodes["dataset_from_index"][3])
    task = frames[start3]["task"]
    raw_obs = []
    for t in range(4):
        o = {k: v[None] for k, v in frames[t].items() if k.startswith("observation.")}
        raw_obs.append({**o, "task": [task]})

    def rollout():
        policy.reset()
        return torch.stack([policy.select_action(pre(o)) for o in raw_obs])

    auto = rollout()
    policy.config.prompt_episode = None
    use_prompts(pre, dataset=frames, episodes=[3])
    torch.testing.assert_close(rollout(), auto, atol=1e-6, rtol=0)
    bank = PromptBank(frames, ["observation.state", "observation.environment_state"], [],
                      max_prompt_steps=cfg.max_prompt_steps, seed=0, rank=0)
    ep = bank.get_episode(3)
    demo = PromptEpisode(-1, 0, {k: ep.data[k] for k in ("observation.state", "observation.environment_state",
                                                         "action")}, ep.timestamps, ep.episode_length)
    use_prompts(pre, prompts=[demo], tasks=[task])
    torch.testing.assert_close(rollout(), auto, atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="environment_state"):
        use_prompts(pre, prompts=[PromptEpisode(-1, 0, {"observation.state": ep.data["observation.state"],
                                                        "action": ep.data["action"]}, ep.timestamps, 5)],
                    tasks=[task])
    # Chunk queue: actions 0,1 come from the chunk predicted at step 0, 2,3 from the one at step 2.
    policy.reset()
    first = policy.predict_action_chunk(pre(raw_obs[0]))
    a = rollout()
    torch.testing.assert_close(a[1], first[:, 1])
    window = {k: torch.stack([pre(raw_obs[s])[k][0] for s in range(3)])[None]
              for k in ("observation.state", "observation.environment_state")}
    third = policy.predict_action_chunk({**pre(raw_obs[2]), **window, "action": torch.cat([a[0], a[1]])[None]})
    torch.testing.assert_close(a[3], third[:, 1], atol=1e-5, rtol=0)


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
    assert policy.model.tokenizer.encoder[0].weight.grad.abs().sum() > 0


def test_interleave_order():
    o, a = torch.zeros(1, 3, 1), torch.ones(1, 3, 1)
    assert interleave(o, a)[0, :, 0].tolist() == [0, 1, 0, 1, 0, 1]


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
    for g in opt.param_groups[:2]:
        g["lr"] = 1e-3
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
            right.append(policy.forward(pre(b))[1]["l1_loss"])
            wrong.append(policy.forward(pre(dict(b, task_index=(b["task_index"] + 1) % 4)))[1]["l1_loss"])
    r, w = sum(right) / len(right), sum(wrong) / len(wrong)
    assert w > 2 * r, f"prompt barely matters: right-task L1 {r:.4f}, wrong-task L1 {w:.4f}"


def test_chunk_ensembler_equals_lerobot_act_and_strides():
    """With a chunk every step the ensemble is LeRobot's ACTTemporalEnsembler; with a chunk every k steps the
    action of step t averages exactly the stored chunks that cover t (oldest weighted exp(0))."""
    from lerobot.policies.act.modeling_act import ACTTemporalEnsembler

    from lerobot_histat.policies.icrt_histat.modeling_icrt_histat import ChunkEnsembler

    torch.manual_seed(0)
    chunks = [torch.randn(2, 5, 3) for _ in range(9)]
    for coeff in (-0.05, 0.01):
        ref, ours = ACTTemporalEnsembler(coeff, 5), ChunkEnsembler(coeff, 5)
        for c in chunks:
            expected = ref.update(c)
            ours.add(c)
            torch.testing.assert_close(ours.next_action(), expected, atol=1e-6, rtol=0)
    ens = ChunkEnsembler(-0.5, 5)
    got = []
    for t in range(9):
        if t % 2 == 0:
            ens.add(chunks[t])
        got.append(ens.next_action())
    # step 5: chunks from steps 2 and 4 cover it (their offsets 3 and 1); the one from step 0 ended at 4.
    w = torch.exp(torch.tensor([0.0, 0.5]))
    expected = (w[0] * chunks[2][:, 3] + w[1] * chunks[4][:, 1]) / w.sum()
    torch.testing.assert_close(got[5], expected, atol=1e-6, rtol=0)
    ens = ChunkEnsembler(0.0, 2)
    ens.add(chunks[0])
    ens.next_action(), ens.next_action()
    with pytest.raises(RuntimeError, match="n_action_steps"):
        ens.next_action()


def test_ema_weights_follow_training_and_drive_inference(state_ds, tmp_path):
    cfg = _cfg(ema_decay=0.9)
    policy, pre, _ = _policy(state_ds, cfg)
    before = policy.model_ema.head[0].weight.clone()
    opt = cfg.get_optimizer_preset().build(policy.get_optim_params())
    assert not any(p is q for g in opt.param_groups for p in g["params"] for q in policy.model_ema.parameters())
    loss, _ = policy.forward(_batch(state_ds, cfg, pre))
    loss.backward()
    opt.step()
    policy.update()  # first update: warm-up decay min(0.9, 1/10) = 0.1
    new = policy.model.head[0].weight.detach()
    torch.testing.assert_close(policy.model_ema.head[0].weight, 0.1 * before + 0.9 * new)
    # Rollouts use the averaged weights; a plain copy of them gives the same actions.
    frames = LeRobotDataset(state_ds.repo_id, root=state_ds.root)
    plain, _, _ = _policy(state_ds, _cfg())
    plain.model.load_state_dict(policy.model_ema.state_dict())
    acts = []
    for p in (policy, plain):
        p.reset()
        acts.append(torch.stack([p.select_action(_obs(frames[t], pre)) for t in range(3)]))
    torch.testing.assert_close(acts[0], acts[1], atol=1e-6, rtol=0)
    policy.save_pretrained(tmp_path / "ema")
    loaded = ICRTHistatPolicy.from_pretrained(tmp_path / "ema")
    torch.testing.assert_close(loaded.model_ema.head[0].weight, policy.model_ema.head[0].weight)
    assert int(loaded.ema_updates) == 1


@pytest.mark.parametrize("policy_type", ["icrt_histat", "act_histat"])
def test_loading_a_checkpoint_never_refits_or_reads_a_dataset(state_ds, tmp_path, monkeypatch, policy_type):
    """``make_policy`` with ``pretrained_path`` (lerobot-train --resume, lerobot-eval) hands the dataset's metadata
    over; the fitted tokenizer must come from the weights, never from refitting on that dataset."""
    from lerobot.configs.policies import PreTrainedConfig

    import lerobot.datasets.lerobot_dataset as lerobot_dataset
    import lerobot_histat.policies.tokenizer_setup as setup

    if policy_type == "icrt_histat":
        policy, pre, _ = _policy(state_ds, _cfg("bin"))
        tok = policy.model.tokenizer
    else:
        from lerobot_histat.policies.act_histat import ACTHistatConfig

        cfg = ACTHistatConfig(device="cpu", chunk_size=4, n_action_steps=4, dim_model=32, n_heads=2,
                              dim_feedforward=64, n_encoder_layers=1, n_decoder_layers=1)
        cfg.tokenizer = TokenizerConfig.get_choice_class("bin")()
        policy = make_policy(cfg, ds_meta=state_ds.meta)
        tok = policy.tokenizer
    assert tok.is_fitted
    policy.save_pretrained(tmp_path / "ckpt")
    fitted = {k: v.clone() for k, v in tok.state_dict().items()}

    def no_dataset(*a, **k):
        raise AssertionError("loading a checkpoint opened a LeRobotDataset")

    monkeypatch.setattr(lerobot_dataset, "LeRobotDataset", no_dataset)
    monkeypatch.setattr(setup, "fit_on_dataset", no_dataset)
    cfg = PreTrainedConfig.from_pretrained(tmp_path / "ckpt")
    cfg.pretrained_path = tmp_path / "ckpt"
    loaded = make_policy(cfg, ds_meta=state_ds.meta)
    loaded_tok = loaded.model.tokenizer if policy_type == "icrt_histat" else loaded.tokenizer
    for k, v in loaded_tok.state_dict().items():
        torch.testing.assert_close(v, fitted[k])
