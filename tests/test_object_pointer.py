"""The object pointer: groups resolved from feature names, exact selection, and its place in icrt_histat."""

from __future__ import annotations

import pytest
import torch

import lerobot_histat.tokenizers  # noqa: F401  (registers tokenizer choices)
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot_histat.datasets.synthetic import write_synthetic_dataset
from lerobot_histat.envs.families.cube_to_zone import CUBE_TO_ZONE
from lerobot_histat.envs.maniskill import environment_state_names
from lerobot_histat.policies.icrt_histat import ICRTHistatConfig, ICRTHistatPolicy
from lerobot_histat.policies.object_pointer import ObjectPointer, ObjectPointerError, resolve_groups, task_labels
from lerobot_histat.tokenizers.base import TokenizerConfig

CUBES, ZONES = CUBE_TO_ZONE.object_groups  # "red_cube,green_cube,blue_cube", "yellow_zone,purple_zone,white_zone"


def test_groups_resolve_from_cube_to_zone_feature_names_in_one_order():
    names = environment_state_names("CubeToZone-red-white-v1")
    cubes, zones = resolve_groups([CUBES, ZONES], names)
    assert [len(m) for m in cubes] == [10, 10, 10] and [len(m) for m in zones] == [6, 6, 6]
    for k in range(10):  # member j's k-th feature is member 0's k-th with the colour swapped
        assert names[cubes[1][k]] == names[cubes[0][k]].replace("red", "green")
        assert names[cubes[2][k]] == names[cubes[0][k]].replace("red", "blue")
    assert {names[i] for i in cubes[0]} == {*(f"red_cube_pose_{a}" for a in ("x", "y", "z", "qw", "qx", "qy", "qz")),
                                            "tcp_to_red_cube_x", "tcp_to_red_cube_y", "tcp_to_red_cube_z"}
    assert names[zones[2][0]] == "white_zone_pos_x"


@pytest.mark.parametrize("groups, names, message", [
    (["red_cube,pink_cube"], None, "needs the names"),
    (["red_cube,pink_cube"], environment_state_names("CubeToZone-red-white-v1"), "'pink_cube'"),
    (["red_cube,white_zone"], environment_state_names("CubeToZone-red-white-v1"), "same features"),
    (["red_cube"], environment_state_names("CubeToZone-red-white-v1"), "two or more"),
])
def test_groups_that_cannot_be_resolved_say_why(groups, names, message):
    with pytest.raises(ObjectPointerError, match=message):
        resolve_groups(groups, names)


def test_a_confident_pointer_passes_exactly_the_pointed_members_features():
    pointer = ObjectPointer(4, [[[0, 1], [2, 3], [4, 5]], [[6], [7]]])
    with torch.no_grad():
        for head in pointer.logits:
            head.weight.zero_()
        pointer.logits[0].bias.copy_(torch.tensor([0.0, 1.0, 0.0]))  # member 1 of the first group
        pointer.logits[1].bias.copy_(torch.tensor([2.0, 0.0]))  # member 0 of the second
    h, x = torch.randn(5, 4), torch.randn(5, 8)
    picked = pointer.picked(h, x)
    torch.testing.assert_close(picked[0], x[:, 2:4])
    torch.testing.assert_close(picked[1], x[:, 6:7])
    # The fusion sees exactly those features (argmax, not the 0.58/0.21/0.21 blend of the softmax).
    seen = []
    pointer.fuse.register_forward_hook(lambda _m, inp, _o: seen.append(inp[0]))
    assert pointer(h, x).shape == (5, 4)
    torch.testing.assert_close(seen[0], torch.cat([h, x[:, 2:4], x[:, 6:7]], -1))


@pytest.fixture(scope="module")
def env_ds(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("op") / "s", "local/op", n_tasks=2, episodes_per_task=2,
                                   episode_len=10, state_dim=4, action_dim=3, camera=None, env_state_dim=4, seed=5)


def _cfg(**kw) -> ICRTHistatConfig:
    return ICRTHistatConfig(device="cpu", n_query_steps=3, chunk_size=2, max_prompt_steps=4, max_seq_len=16,
                            d_model=16, n_layers=1, n_heads=2, state_hidden_dim=16, action_proj_hidden_dim=16,
                            head_hidden_dim=16, temporal_ensemble_coeff=None, n_action_steps=1,
                            tokenizer=TokenizerConfig.get_choice_class("mlp")(), **kw)


@pytest.mark.parametrize("source", ["decoder", "prompt"])
def test_icrt_with_a_pointer_trains_saves_and_acts_the_same_after_loading(env_ds, tmp_path, source):
    cfg = _cfg(object_pointer_groups=["e0,e1,e2"], object_pointer_source=source)
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=env_ds.meta)
    assert policy.config.object_pointer_index == [[[0], [1], [2]]]  # resolved from the dataset's names
    pre, post = make_pre_post_processors(cfg, dataset_stats=env_ds.meta.stats)
    from lerobot.datasets.factory import resolve_delta_timestamps

    wds = LeRobotDataset(env_ds.repo_id, root=env_ds.root, delta_timestamps=resolve_delta_timestamps(cfg, env_ds.meta))
    batch = pre(torch.utils.data.default_collate([wds[i] for i in (0, 5, 12)]))
    loss, _ = policy.forward(batch)
    loss.backward()
    # The action loss trains the fusion of the picked features (its zero-initialised last layer first).
    assert policy.model.pointer.fuse[-1].weight.grad.abs().sum() > 0

    for p in (policy, pre, post):
        p.save_pretrained(tmp_path / "ckpt")
    loaded = ICRTHistatPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.config.object_pointer_index == [[[0], [1], [2]]]
    frames = LeRobotDataset(env_ds.repo_id, root=env_ds.root)
    acts = []
    for p in (policy, loaded):
        p.eval()
        p.reset()
        steps = []
        for t in range(3):
            f = frames[t]
            obs = pre({k: v[None] for k, v in f.items() if k.startswith("observation.")} | {"task": [f["task"]]})
            steps.append(p.select_action(obs))
        acts.append(torch.stack(steps))
    torch.testing.assert_close(acts[0], acts[1], atol=1e-6, rtol=0)


def test_the_prompt_scorer_scores_each_member_by_its_own_features_with_shared_weights():
    """Swapping two members' features in the prompt swaps their logits (one network for the group): what makes
    a pick depend on what the demonstration does with an object, not on which object it is."""
    pointer = ObjectPointer(4, [[[0, 1], [2, 3], [4, 5]]], source="prompt", context_dim=2)
    env = torch.randn(2, 5, 6)
    ctx, pad = torch.randn(2, 5, 2), torch.tensor([[False] * 5, [False, False, False, True, True]])
    prompt = {"observation.environment_state": env, "observation.state": ctx, "is_pad": pad}
    logits = pointer.prompt_logits(prompt, ["observation.state"])[0]
    swapped = env[..., [2, 3, 0, 1, 4, 5]]
    logits_swapped = pointer.prompt_logits({**prompt, "observation.environment_state": swapped},
                                           ["observation.state"])[0]
    torch.testing.assert_close(logits_swapped, logits[:, [1, 0, 2]])
    # padded frames are never a member's best frame
    env_junk = env.clone()
    env_junk[1, 3:] = 1e3
    junk = pointer.prompt_logits({**prompt, "observation.environment_state": env_junk}, ["observation.state"])[0]
    torch.testing.assert_close(junk[1], logits[1])
    # per sample, every step of its rollout reads its prompt's pick
    h, x = torch.randn(2, 3, 4), torch.randn(2, 3, 6)
    picked = pointer.picked(h, x, [logits])[0]
    best = logits.argmax(-1)
    for b in range(2):
        torch.testing.assert_close(picked[b], x[b][:, 2 * best[b]: 2 * best[b] + 2])
    with pytest.raises(ValueError, match="prompt's logits"):
        pointer(h, x)


def test_a_prompt_sourced_pointer_without_prompts_is_refused():
    with pytest.raises(ValueError, match="object_pointer_source=decoder"):
        _cfg(object_pointer_groups=["e0,e1"], object_pointer_source="prompt", use_prompt=False)
    with pytest.raises(ValueError, match="object_pointer_source must be one of"):
        _cfg(object_pointer_groups=["e0,e1"], object_pointer_source="state")


def test_a_pointer_without_resolved_indices_is_refused(env_ds):
    cfg = make_policy(_cfg(), ds_meta=env_ds.meta).config  # features filled in
    cfg.object_pointer_groups = ["e0,e1"]
    with pytest.raises(ValueError, match="never resolved"):
        ICRTHistatPolicy(cfg)


def test_task_text_names_the_pointers_targets():
    labels = task_labels([CUBES, ZONES], ["put the red cube in the white zone", "put the Blue cube in the yellow zone",
                                          "pick up a cube", "put the red cube on the green cube in the purple zone"])
    assert labels.tolist() == [[0, 2], [2, 0], [-1, -1], [-1, 1]]


@pytest.mark.parametrize("source", ["decoder", "prompt"])
def test_the_pointer_learns_the_named_object_from_the_task_text(env_ds, source):
    """The label loss trains the pointer towards the member the task text names (the synthetic tasks' texts
    are rewritten to name feature e0 or e1)."""
    cfg = _cfg(object_pointer_groups=["e0,e1"], object_pointer_source=source)
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=env_ds.meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=env_ds.meta.stats)
    from lerobot.datasets.factory import resolve_delta_timestamps

    wds = LeRobotDataset(env_ds.repo_id, root=env_ds.root, delta_timestamps=resolve_delta_timestamps(cfg, env_ds.meta))
    batch = pre(torch.utils.data.default_collate([wds[i] for i in range(0, len(wds), 3)]))
    batch["task"] = ["move to e0" if "0" in t else "move to e1" for t in batch["task"]]
    if source == "prompt":  # it can only pick what the prompt shows: the named member's feature is marked there
        env = batch["prompt.observation.environment_state"]
        for b, g in enumerate(batch["prompt_index"].tolist()):
            env[g, :, 0 if batch["task"][b].endswith("e0") else 1] = 3.0
    opt = torch.optim.Adam(policy.parameters(), 3e-3)
    infos = []
    for _ in range(60):
        loss, info = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        infos.append(info)
    assert infos[-1]["pointer_ce"] < 0.5 * infos[0]["pointer_ce"]
    assert infos[-1]["pointer_acc"] == 1.0
    batch.pop("task")
    with pytest.raises(ValueError, match="task text"):
        policy.forward(batch)
