"""Episode progress (HiST-AT's timestamps): one definition, used by both policies, the prompt bank and metrics."""

import numpy as np
import pytest
import torch

from lerobot_histat.datasets.episode_progress import EpisodeTable, progress


def test_progress_clamps_to_the_episode_and_handles_one_frame_episodes():
    got = progress(torch.tensor([-2, 0, 2, 4, 9]), torch.tensor(5))
    assert torch.allclose(got, torch.tensor([0.0, 0.0, 0.5, 1.0, 1.0]))
    assert progress(np.array([0, 3]), np.array([1, 1])).tolist() == [0.0, 0.0]
    assert progress(np.arange(3), 3).dtype == np.float32


def test_window_progress_turns_global_indices_into_per_episode_progress():
    # episode 0: global indices 0..4 (5 frames); episode 2: 5..7 (3 frames); episode 1 absent
    table = EpisodeTable({0: 0, 2: 5}, {0: 5, 2: 3})
    got = table.window_progress(torch.tensor([0, 2]), torch.tensor([1, 6]), torch.tensor([-2, 0, 3]))
    # episode 0, frame 1: frames -1, 1, 4 -> 0, 1/4, 1; episode 2, frame 1: frames -1, 1, 4 -> 0, 1/2, 1
    assert torch.allclose(got, torch.tensor([[0.0, 0.25, 1.0], [0.0, 0.5, 1.0]]))
    assert table.knows(torch.tensor([0, 2])) and not table.knows(torch.tensor([1]))
    with pytest.raises(KeyError, match="another dataset"):
        table.window_progress(torch.tensor([1]), torch.tensor([0]), torch.tensor([0]))
