"""Observation tokens: entities found from feature names by one rule, their encoder, and the policy built on
them (refusing prompts whose names differ, never reading the task text)."""

from __future__ import annotations

import json

import pytest
import torch

import lerobot_histat.tokenizers  # noqa: F401  (registers tokenizer choices)
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot_histat.datasets.prompt_bank import PromptBankError
from lerobot_histat.datasets.synthetic import write_synthetic_dataset
from lerobot_histat.envs.maniskill import environment_state_names
from lerobot_histat.policies.entity_tokens import (
    EntityLayout,
    EntityTokenEncoder,
    FeatureNamesMismatchError,
    PromptMemory,
    alike_groups,
    check_feature_names,
    find_entities,
)
from lerobot_histat.policies.icrt_histat import ICRTHistatConfig, ICRTHistatPolicy
from lerobot_histat.tokenizers.base import TokenizerConfig

POSE = ("x", "y", "z", "qw", "qx", "qy", "qz")


def test_cube_to_zone_names_give_one_entity_per_cube_and_zone():
    names = environment_state_names("CubeToZone-red-white-v1")
    layout = find_entities(names, len(names))
    assert layout.rule == "entities"
    assert [e.name for e in layout.entities] == ["red", "green", "blue", "yellow", "purple", "white"]
    cubes, zones = layout.entities[:3], layout.entities[3:]
    assert len({e.kind for e in cubes}) == 1 and len({e.kind for e in zones}) == 1 and cubes[0].kind != zones[0].kind
    # each cube holds its own pose and its own gripper offset, in one shared order
    assert [names[i] for i in cubes[1].index] == [f"green_cube_pose_{a}" for a in POSE] + [
        f"tcp_to_green_cube_{a}" for a in "xyz"]
    for e in layout.entities:  # same layout within a kind: member j's k-th feature is member 0's, renamed
        first = next(f for f in layout.entities if f.kind == e.kind)
        assert [names[i].replace(e.name, "{}") for i in e.index] == [names[i].replace(first.name, "{}")
                                                                     for i in first.index]
    assert sorted(i for e in layout.entities for i in e.index) == list(range(len(names)))
    assert EntityLayout.from_config(json.loads(json.dumps(layout.to_config()))) == layout
    # the entity pointer's groups, found, not declared: the cubes and the zones
    assert alike_groups(layout) == [[0, 1, 2], [3, 4, 5]]


def test_single_object_tasks_and_other_layouts():
    pick = environment_state_names("PickCube-v1")
    layout = find_entities(pick, len(pick))
    assert [(e.name, len(e.index)) for e in layout.entities] == [("cube_pose", 7), ("goal_pos", 3)]
    assert len(set(e.kind for e in layout.entities)) == 2  # nothing repeats: no shared encoder
    assert alike_groups(layout) == []  # nothing to pick from (the entity pointer refuses this layout)
    # a repeated layout found wherever the differing word sits, and objects that appear in one block only
    names = [f"obj_{c}_{a}" for c in ("a", "b") for a in "xyz"] + ["door_angle", "door_open"]
    layout = find_entities(names, len(names))
    assert [e.name for e in layout.entities] == ["a", "b", "door"]
    assert layout.entities[0].kind == layout.entities[1].kind == "obj_{}"


@pytest.mark.parametrize("names, dim, rule, sizes", [
    (None, 20, "chunks", [8, 8, 4]),
    ([f"env_state_{i}" for i in range(20)], 20, "chunks", [8, 8, 4]),  # generated names mean nothing
    (["a_x", "a_x", "b_x"], 3, "single", [3]),  # duplicates
    (["a_x", "b_x"], 3, "single", [3]),  # wrong length
    (None, 6, "single", [6]),
    (["gripper_x", "gripper_y"], 2, "single", [2]),  # one block
])
def test_without_usable_names_the_vector_is_chunked_or_kept_whole_and_says_so(names, dim, rule, sizes):
    layout = find_entities(names, dim, chunk_size=8)
    assert layout.rule == rule and [len(e.index) for e in layout.entities] == sizes
    assert layout.describe().startswith(rule)


def test_entities_of_a_kind_share_weights_and_differ_by_identity_only():
    names = environment_state_names("CubeToZone-red-white-v1")
    layout = find_entities(names, len(names))
    enc = EntityTokenEncoder("env", layout, "robot", 5, {}, d_model=16, hidden=16)
    assert enc.tokens_per_step == 7  # six objects and the robot
    x = {"env": torch.randn(2, 3, 48), "robot": torch.randn(2, 3, 5)}
    out = enc(x, lead=2)
    assert out.shape == (2, 3, 7, 16)
    # swapping the red and green cubes' features swaps their tokens up to their identity embeddings
    swapped = x["env"].clone()
    red, green = list(layout.entities[0].index), list(layout.entities[1].index)
    swapped[..., red], swapped[..., green] = x["env"][..., green], x["env"][..., red]
    out2 = enc({"env": swapped, "robot": x["robot"]}, lead=2)
    ident = enc.identity
    torch.testing.assert_close(out2[:, :, 0] - ident[0], out[:, :, 1] - ident[1])
    torch.testing.assert_close(out2[:, :, 1] - ident[1], out[:, :, 0] - ident[0])


def test_camera_cells_are_tokens():
    from lerobot_histat.policies.observation_encoder import resnet18_trunk

    enc = EntityTokenEncoder(None, None, "robot", 4, {"cam": (3, 64, 64)}, d_model=16,
                             trunk_factory=lambda c: resnet18_trunk(c))
    assert enc.tokens_per_step == 2 * 2 + 1  # a 64x64 image -> a 2x2 map of ResNet-18 cells, then the robot
    assert enc({"cam": torch.rand(3, 3, 64, 64), "robot": torch.randn(3, 4)}, lead=1).shape == (3, 5, 16)


def test_names_in_another_order_are_refused_naming_both():
    want = {"observation.environment_state": ["red_x", "green_x"]}
    check_feature_names(want, {"observation.environment_state": ["red_x", "green_x"]}, "here")
    with pytest.raises(FeatureNamesMismatchError, match=r"green_x.*red_x.*red_x.*green_x|Checkpoint"):
        check_feature_names(want, {"observation.environment_state": ["green_x", "red_x"]}, "here")


# -- the policy ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("ent") / "s", "local/ent", n_tasks=2, episodes_per_task=2,
                                   episode_len=10, state_dim=4, action_dim=3, camera=None, env_state_dim=6, seed=7)


def _cfg(**kw) -> ICRTHistatConfig:
    return ICRTHistatConfig(device="cpu", n_query_steps=3, chunk_size=2, max_prompt_steps=4, d_model=16, n_layers=1,
                            n_heads=2, state_hidden_dim=16, action_proj_hidden_dim=16, head_hidden_dim=16,
                            temporal_ensemble_coeff=None, n_action_steps=1, observation_tokens="entities",
                            tokenizer=TokenizerConfig.get_choice_class("mlp")(), **kw)


def _obs(frame, pre, task=None):
    obs = {k: v[None] for k, v in frame.items() if k.startswith("observation.")}
    return pre(obs | {"task": [task or frame["task"]]})


def test_policy_finds_entities_from_the_dataset_trains_saves_and_loads(ds, tmp_path):
    cfg = _cfg()
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=ds.meta)
    # the synthetic names e0..e5 are six alike objects: six tokens of one kind, then the robot and the action
    assert policy.config.entity_layout["rule"] == "entities" and len(policy.config.entity_layout["entities"]) == 6
    assert policy.model.tokens_per_step == 8
    assert policy.config.max_seq_len >= 8 * (4 + 3)
    assert policy.config.feature_names["observation.environment_state"] == [f"e{i}" for i in range(6)]
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    from lerobot.datasets.factory import resolve_delta_timestamps

    wds = LeRobotDataset(ds.repo_id, root=ds.root, delta_timestamps=resolve_delta_timestamps(cfg, ds.meta))
    batch = pre(torch.utils.data.default_collate([wds[i] for i in (0, 7, 15)]))
    loss, _ = policy.forward(batch)
    loss.backward()
    assert policy.model.obs_encoder.identity.grad.abs().sum() > 0
    for p in (policy, pre, post):
        p.save_pretrained(tmp_path / "ckpt")
    loaded = ICRTHistatPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.config.entity_layout == policy.config.entity_layout
    frames = LeRobotDataset(ds.repo_id, root=ds.root)
    acts = []
    for p in (policy, loaded):
        p.eval()
        p.reset()
        acts.append(torch.stack([p.select_action(_obs(frames[t], pre)) for t in range(3)]))
    torch.testing.assert_close(acts[0], acts[1], atol=1e-6, rtol=0)


def test_no_task_text_reaches_the_policy_with_a_fixed_prompt(ds):
    policy = make_policy(_cfg(), ds_meta=ds.meta)
    pre, _ = make_pre_post_processors(policy.config, dataset_stats=ds.meta.stats)
    frames = LeRobotDataset(ds.repo_id, root=ds.root)
    tasks = sorted({frames[i]["task"] for i in range(len(frames))})
    # one demonstration for every env whatever its task text (a user's --policy.prompt_task)
    policy.config.prompt_task = frames[int(ds.meta.episodes["dataset_from_index"][1])]["task"]
    policy.use_prompts(ds.root, repo_id=ds.repo_id, episodes=[1], preprocessor=pre)
    policy.eval()
    runs = []
    for text in [tasks[0], tasks[1], "put the banana in the fridge"]:
        policy.reset()
        runs.append(torch.stack([policy.select_action(_obs(frames[t], pre, task=text)) for t in range(4)]))
    torch.testing.assert_close(runs[0], runs[1], atol=0, rtol=0)
    torch.testing.assert_close(runs[0], runs[2], atol=0, rtol=0)


def test_a_prompt_dataset_with_reordered_names_is_refused_naming_both(ds, tmp_path):
    policy = make_policy(_cfg(), ds_meta=ds.meta)
    pre, _ = make_pre_post_processors(policy.config, dataset_stats=ds.meta.stats)
    other = write_synthetic_dataset(tmp_path / "o", "local/ent_o", n_tasks=2, episodes_per_task=1, episode_len=10,
                                    state_dim=4, action_dim=3, camera=None, env_state_dim=6, seed=8)
    info_path = other.root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["features"]["observation.environment_state"]["names"] = [f"e{i}" for i in (1, 0, 2, 3, 4, 5)]
    info_path.write_text(json.dumps(info))
    with pytest.raises(PromptBankError, match=r"names of 'observation.environment_state' differ.*'e0', 'e1'.*'e1', 'e0'"):
        policy.use_prompts(other.root, repo_id="local/ent_o", preprocessor=pre)


# -- the prompt's memory per slot (--policy.prompt_memory) ------------------------------------------------
def test_prompt_memory_is_shared_across_slots_and_ignores_padded_frames():
    torch.manual_seed(0)
    mem = PromptMemory(d_model=8, hidden=16)
    obs, act = torch.randn(2, 5, 4, 8), torch.randn(2, 5, 8)  # 2 prompts, 5 frames, 3 slots + the robot
    valid = torch.tensor([[True] * 5, [True, True, True, False, False]])
    out = mem(obs, act, valid)
    assert out.shape == (2, 3, 8)
    # one network for every slot: permuting the slots permutes their memories, nothing else
    perm = torch.tensor([2, 0, 1])
    swapped = torch.cat([obs[:, :, perm], obs[:, :, 3:]], dim=2)
    torch.testing.assert_close(mem(swapped, act, valid), out[:, perm])
    # a padded frame is never read; a valid one is
    changed = obs.clone()
    changed[1, 4] += 10.0
    torch.testing.assert_close(mem(changed, act, valid)[1], out[1], atol=0, rtol=0)
    changed[1, 0] += 10.0
    assert not torch.allclose(mem(changed, act, valid)[1], out[1])


def test_prompt_memory_needs_entity_tokens_and_prompts():
    with pytest.raises(ValueError, match="prompt_memory=true.*observation_tokens=entities"):
        ICRTHistatConfig(observation_tokens="step", prompt_memory=True)
    with pytest.raises(ValueError, match="prompt_memory=true.*use_prompt=true"):
        ICRTHistatConfig(observation_tokens="entities", prompt_memory=True, use_prompt=False)


POINTERS = {"memory only": {}, "entity pointer": {"entity_pointer": True},
            "per step, 2 heads": {"entity_pointer": True, "entity_pointer_per_step": True, "entity_pointer_heads": 2}}


@pytest.mark.parametrize("pointer", list(POINTERS))
def test_policy_with_prompt_memory_trains_it_reads_it_at_inference_and_saves_it(ds, tmp_path, pointer):
    cfg = _cfg(prompt_memory=True, **POINTERS[pointer])
    entity_pointer = cfg.entity_pointer
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=ds.meta)
    if entity_pointer:
        # the six synthetic entities are one kind: one group, found from the names, of all six
        assert policy.model.n_entity_groups == 1 and policy.model.slots_0.tolist() == list(range(6))
        # one pick per head, each reading one member's feature (the fusion's input: decoder state + picks)
        assert policy.model.pick_group == [0] * cfg.entity_pointer_heads
        assert policy.model.pointer.fuse[0].in_features == cfg.d_model + cfg.entity_pointer_heads
        torch.nn.init.normal_(policy.model.pointer.fuse[-1].weight)  # (zero at init: the picks enter as they help)
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    from lerobot.datasets.factory import resolve_delta_timestamps

    wds = LeRobotDataset(ds.repo_id, root=ds.root, delta_timestamps=resolve_delta_timestamps(cfg, ds.meta))
    batch = pre(torch.utils.data.default_collate([wds[i] for i in (0, 7, 15)]))
    loss, _ = policy.forward(batch)
    loss.backward()  # the action loss alone trains the memory: no label, no declaration
    assert policy.model.prompt_memory.frame[0].weight.grad.abs().sum() > 0
    if entity_pointer:  # the action loss alone trains the picks (straight through the argmax)
        for score in policy.model.pointer_score:
            params = [score.key.weight, score.query.weight] if cfg.entity_pointer_per_step else [score.weight]
            assert all(w.grad.abs().sum() > 0 for w in params)
    for p in (policy, pre, post):
        p.save_pretrained(tmp_path / "ckpt")
    loaded = ICRTHistatPolicy.from_pretrained(tmp_path / "ckpt")
    frames = LeRobotDataset(ds.repo_id, root=ds.root)
    policy.config.prompt_task = loaded.config.prompt_task = frames[0]["task"]

    def rollout(p, episodes=(0,)):
        p.use_prompts(ds.root, repo_id=ds.repo_id, episodes=list(episodes), preprocessor=pre)
        p.eval()
        p.reset()
        return torch.stack([p.select_action(_obs(frames[t], pre)) for t in range(3)])

    base = rollout(policy)
    torch.testing.assert_close(rollout(loaded), base, atol=1e-6, rtol=0)
    # the stateless path reads the memory as the rollout does
    chunk = policy.predict_action_chunk(_obs(frames[0], pre))
    torch.testing.assert_close(chunk[:, 0], base[0], atol=1e-6, rtol=0)
    # the query steps read it: without it the actions move
    with torch.no_grad():
        policy.model.prompt_memory.out.weight.zero_()
        policy.model.prompt_memory.out.bias.zero_()
    assert not torch.allclose(rollout(policy), base)


def test_entity_pointer_needs_the_memory_and_no_declared_groups_and_reads_no_task_text(ds):
    with pytest.raises(ValueError, match="entity_pointer=true.*prompt_memory=true"):
        ICRTHistatConfig(observation_tokens="entities", entity_pointer=True)
    with pytest.raises(ValueError, match="entity_pointer=true.*object_pointer_groups"):
        ICRTHistatConfig(observation_tokens="entities", prompt_memory=True, entity_pointer=True,
                         object_pointer_groups=["a,b"])
    policy = make_policy(_cfg(prompt_memory=True, entity_pointer=True), ds_meta=ds.meta)
    torch.nn.init.normal_(policy.model.pointer.fuse[-1].weight)
    pre, _ = make_pre_post_processors(policy.config, dataset_stats=ds.meta.stats)
    frames = LeRobotDataset(ds.repo_id, root=ds.root)
    policy.config.prompt_task = frames[0]["task"]
    policy.use_prompts(ds.root, repo_id=ds.repo_id, episodes=[0], preprocessor=pre)
    policy.eval()
    runs = []
    for text in [frames[0]["task"], "put the banana in the fridge"]:
        policy.reset()
        runs.append(torch.stack([policy.select_action(_obs(frames[t], pre, task=text)) for t in range(3)]))
    torch.testing.assert_close(runs[0], runs[1], atol=0, rtol=0)


def test_a_per_step_entity_pointer_picks_from_the_decoder_state_and_the_memory(ds):
    with pytest.raises(ValueError, match="entity_pointer_per_step=True.*entity_pointer=true"):
        ICRTHistatConfig(observation_tokens="entities", prompt_memory=True, entity_pointer_per_step=True)
    with pytest.raises(ValueError, match="entity_pointer_heads=2.*entity_pointer=true"):
        ICRTHistatConfig(observation_tokens="entities", prompt_memory=True, entity_pointer_heads=2)
    with pytest.raises(ValueError, match="entity_pointer_heads must be >= 1"):
        ICRTHistatConfig(observation_tokens="entities", prompt_memory=True, entity_pointer=True,
                         entity_pointer_heads=0)
    torch.manual_seed(0)
    policy = make_policy(_cfg(prompt_memory=True, entity_pointer=True, entity_pointer_per_step=True,
                              entity_pointer_heads=2), ds_meta=ds.meta)
    m = policy.model
    assert m.pointer_logits(None, torch.zeros(1, 6, 16)) is None  # no per-prompt pick
    memory = torch.randn(2, 6, 16)
    h = torch.randn(2, 5, 16)  # 2 samples x 5 query steps
    from lerobot_histat.policies.icrt_histat.rollout import PromptReadout

    logits = m.step_pointer_logits(h, PromptReadout(None, memory))
    assert len(logits) == 2 and all(lg.shape == (2, 5, 6) for lg in logits)
    # the two heads score differently, and a pick follows the step: the argmax is not the same at every step
    assert not torch.allclose(logits[0], logits[1])
    picks = logits[0].argmax(-1)
    assert (picks != picks[:, :1]).any()
    # one step at a time (a rollout) gives the same logits as the whole window (training)
    torch.testing.assert_close(m.step_pointer_logits(h[:, 3], PromptReadout(None, memory))[0], logits[0][:, 3])
    # the member's memory moves its own score: swapping two members' memory swaps their scores
    swapped = memory.clone()
    swapped[:, [0, 1]] = memory[:, [1, 0]]
    again = m.step_pointer_logits(h, PromptReadout(None, swapped))[0]
    torch.testing.assert_close(again[..., [1, 0]], logits[0][..., [0, 1]])
    with pytest.raises(ValueError, match="prompt's readout"):
        m.step_pointer_logits(h, None)
