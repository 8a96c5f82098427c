"""Binary action dimensions: found from LeRobot's statistics, snapped by a post-processor step that saves,
loads and can be added to a checkpoint trained without it."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets.compute_stats import aggregate_stats, get_feature_stats
from lerobot.policies.factory import make_pre_post_processors
from lerobot.processor import PolicyProcessorPipeline, UnnormalizerProcessorStep
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action

import lerobot_histat.tokenizers  # noqa: F401  (registers tokenizer choices)
from lerobot_histat.policies.binary_actions import (
    SnapBinaryActionsStep,
    add_binary_action_snap,
    binary_action_levels,
)
from lerobot_histat.policies.icrt_histat import ICRTHistatConfig


def _actions(rng, n):
    """Columns: continuous, a gripper in {-1, 1}, constant, three values with mass at both ends, {0, 0.04}."""
    return np.stack([rng.normal(0, 0.3, n), rng.choice([-1.0, 1.0], n, p=[0.3, 0.7]), np.full(n, 0.5),
                     rng.choice([-1.0, 0.0, 1.0], n), rng.choice([0.0, 0.04], n)], axis=1).astype(np.float32)


def _stats(seed=0, episodes=5):
    """LeRobot's own statistics code, per episode then aggregated, as a recorded dataset's are."""
    rng = np.random.default_rng(seed)
    per_episode = [{"action": get_feature_stats(_actions(rng, int(rng.integers(20, 200))), axis=0, keepdims=False)}
                   for _ in range(episodes)]
    return aggregate_stats(per_episode)


def _stats_with_state():
    """:func:`_stats` plus identity statistics of the 3-number state the configs below read."""
    stats = _stats()
    stats["observation.state"] = {k: np.zeros(3, np.float32) if k != "std" else np.ones(3, np.float32)
                                  for k in ("min", "max", "mean", "std")}
    return stats


def test_binary_dimensions_are_found_from_the_statistics_alone():
    levels = binary_action_levels(_stats())
    assert sorted(levels) == [1, 4]
    assert levels[1] == pytest.approx((-1.0, 1.0))
    assert levels[4] == pytest.approx((0.0, 0.04))
    assert binary_action_levels({}) == {}
    assert binary_action_levels({"action": {"min": [0.0], "max": [1.0]}}) == {}  # no mean / std: nothing claimed


def test_the_step_snaps_to_the_nearer_value_and_leaves_other_dimensions():
    step = SnapBinaryActionsStep(dims=[1], low=[-1.0], high=[1.0])
    a = torch.tensor([[0.3, 0.24, 7.0], [0.3, -0.4, 7.0], [0.3, 0.0, 7.0]])
    out = step.action(a)
    assert out[:, 1].tolist() == [1.0, -1.0, 1.0]  # a tie (the midpoint) opens
    torch.testing.assert_close(out[:, [0, 2]], a[:, [0, 2]])
    assert a[1, 1] == pytest.approx(-0.4)  # the input is not modified
    with pytest.raises(ValueError, match="does not exist in an action of 1 dimensions"):
        step.action(torch.zeros(2, 1))
    with pytest.raises(ValueError, match="low < high"):
        SnapBinaryActionsStep(dims=[0], low=[1.0], high=[1.0])
    with pytest.raises(ValueError, match="one entry per dimension"):
        SnapBinaryActionsStep(dims=[0, 1], low=[0.0], high=[1.0])


def _config(snap: bool) -> ICRTHistatConfig:
    cfg = ICRTHistatConfig(device="cpu", snap_binary_actions=snap)
    cfg.input_features = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(3,))}
    cfg.output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(5,))}
    return cfg


def test_the_post_processor_snaps_after_unnormalising_and_keeps_the_step_when_saved(tmp_path):
    stats = _stats_with_state()
    _pre, plain = make_pre_post_processors(_config(False), dataset_stats=stats)
    _pre, snapping = make_pre_post_processors(_config(True), dataset_stats=stats)
    normalised = torch.randn(64, 5)
    raw, snapped = plain(normalised), snapping(normalised)
    assert set(snapped[:, 1].tolist()) <= {-1.0, 1.0}
    assert set(snapped[:, 4].tolist()) <= {0.0, float(np.float32(0.04))}
    assert len(set(raw[:, 1].tolist())) > 2  # the network's raw outputs lie in between
    torch.testing.assert_close(snapped[:, [0, 2, 3]], raw[:, [0, 2, 3]])
    torch.testing.assert_close(snapped[:, 1], torch.where(raw[:, 1] >= 0, 1.0, -1.0))

    snapping.save_pretrained(tmp_path)  # what lerobot-train saves and lerobot-eval loads
    loaded = PolicyProcessorPipeline.from_pretrained(tmp_path, config_filename="policy_postprocessor.json",
                                                     to_transition=policy_action_to_transition,
                                                     to_output=transition_to_policy_action)
    assert any(isinstance(s, SnapBinaryActionsStep) for s in loaded.steps)
    torch.testing.assert_close(loaded(normalised), snapped)

    # a checkpoint trained without it: the same step, from its unnormaliser's statistics, right after it
    step = add_binary_action_snap(plain)
    kinds = [type(s) for s in plain.steps]
    assert kinds.index(SnapBinaryActionsStep) == kinds.index(UnnormalizerProcessorStep) + 1
    assert step.dims == [1, 4]
    torch.testing.assert_close(plain(normalised), snapped)
    assert add_binary_action_snap(plain) is step and len(plain.steps) == len(kinds)  # added once


def test_a_post_processor_without_an_unnormaliser_is_refused():
    with pytest.raises(ValueError, match="no UnnormalizerProcessorStep"):
        add_binary_action_snap(PolicyProcessorPipeline(steps=[]))


def test_the_tables_add_the_step_to_every_loaded_checkpoint_when_asked():
    from argparse import Namespace

    from lerobot_histat.bench.prompt_table import load_models

    stats = _stats_with_state()

    def load(_path):
        _pre, post = make_pre_post_processors(_config(False), dataset_stats=stats)
        return object(), _pre, post

    for snap in (False, True):
        a = Namespace(checkpoint=None, bc_checkpoint="bc", oracle_checkpoint="oracle", snap_binary_actions=snap)
        models = load_models(a, load, prompt_ds=None)
        for _policy, _pre, post in models.values():
            assert any(isinstance(s, SnapBinaryActionsStep) for s in post.steps) == snap
