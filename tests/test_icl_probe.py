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
