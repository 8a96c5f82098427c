"""benchmarks/icl_learnability_probe.py: the history a rollout builds is the one the probe trained on."""

from __future__ import annotations

import numpy as np

from benchmarks.icl_learnability_probe import History, with_history


def test_rollout_history_matches_the_training_features_across_an_episode_boundary():
    rng = np.random.default_rng(0)
    lengths, k = (5, 3), 2
    x = rng.normal(size=(sum(lengths), 4)).astype(np.float32)
    a = rng.normal(size=(sum(lengths), 2)).astype(np.float32)
    episode = np.repeat(np.arange(len(lengths)), lengths)
    frame = np.concatenate([np.arange(n) for n in lengths])
    trained = with_history(x, a, episode, frame, k)
    assert trained.shape == (len(x), 4 + k * (4 + 2))
    start = 0
    for n in lengths:  # each episode's rollout starts with an empty memory
        memory = History(k, action_dim=2)
        for t in range(n):
            np.testing.assert_allclose(memory.features(x[start + t]), trained[start + t], atol=1e-6)
            memory.push(x[start + t], a[start + t])
        start += n
    # the second episode's first frame sees nothing of the first episode
    assert not trained[lengths[0], 4:].any()
    assert with_history(x, a, episode, frame, 0) is x


def test_named_features_append_the_named_cubes_and_zones_own_features():
    from benchmarks.icl_learnability_probe import named_features
    from lerobot_histat.envs.families.cube_to_zone import CUBE_TO_ZONE
    from lerobot_histat.envs.maniskill import environment_state_names

    names = environment_state_names("CubeToZone-red-white-v1") + CUBE_TO_ZONE.one_hot_names
    state_dim = 3
    x = np.random.default_rng(1).normal(size=(2, state_dim + len(names))).astype(np.float32)
    hots = [state_dim + names.index(n) for n in CUBE_TO_ZONE.one_hot_names]
    x[:, hots] = 0
    x[0, state_dim + names.index("task_cube_green")] = x[0, state_dim + names.index("task_zone_white")] = 1
    x[1, state_dim + names.index("task_cube_red")] = x[1, state_dim + names.index("task_zone_yellow")] = 1
    out = named_features(names, state_dim)(x)
    extra = [n for n in names if n.startswith("green_cube") or n.startswith("tcp_to_green_cube")] + \
            [n for n in names if n.startswith("white_zone") or n.startswith("tcp_to_white_zone")]
    np.testing.assert_array_equal(out[0, x.shape[1]:], x[0, [state_dim + names.index(n) for n in extra]])
    assert out.shape == (2, x.shape[1] + 10 + 6)
    assert out[1, x.shape[1]] == x[1, state_dim + names.index("red_cube_pose_x")]
