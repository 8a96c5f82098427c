"""Prompt bank: other-episode sampling per task, reproducibility, single-episode tasks, subsampling."""

import numpy as np
import pytest
import torch

from lerobot_histat.datasets.prompt_bank import PromptBank, PromptBankError, subsample_indices
from lerobot_histat.datasets.synthetic import write_synthetic_dataset


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("pb") / "d", "local/pb", n_tasks=3, episodes_per_task=3,
                                   episode_len=(12, 20), state_dim=4, action_dim=3, camera=(16, 16), seed=1)


@pytest.fixture(scope="module")
def single(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("pb1") / "d", "local/pb1", n_tasks=2, episodes_per_task=1,
                                   episode_len=8, state_dim=4, action_dim=3, camera=None, seed=2)


def _bank(ds, **kw):
    kw.setdefault("seed", 0)
    kw.setdefault("rank", 0)
    return PromptBank(ds, ["observation.state"], ["observation.images.front"], max_prompt_steps=10, **kw)


def test_samples_other_episode_of_same_task(ds):
    bank = _bank(ds)
    assert sorted(len(v) for v in bank.episodes_by_task.values()) == [3, 3, 3]
    for q in range(ds.meta.total_episodes):
        t = bank.episode_task[q]
        drawn = {bank.sample_episode(q, t) for _ in range(30)}
        assert q not in drawn
        assert drawn == set(bank.episodes_by_task[t]) - {q}  # both other episodes get drawn


def test_episode_content_matches_dataset_frames(ds):
    bank = _bank(ds)
    ep = bank.get_episode(4)
    n = bank.episode_len[4]
    offs = subsample_indices(n, 10, "uniform")
    assert ep.n_steps == len(offs) <= 10 and offs[0] == 0 and offs[-1] == n - 1
    start = bank.episode_from[4]
    for j, o in enumerate(offs[:3]):
        frame = ds[start + int(o)]
        assert frame["episode_index"].item() == 4
        torch.testing.assert_close(ep.data["observation.state"][j], frame["observation.state"])
        torch.testing.assert_close(ep.data["action"][j], frame["action"])
        torch.testing.assert_close(ep.data["observation.images.front"][j], frame["observation.images.front"])
    torch.testing.assert_close(ep.timestamps, torch.tensor(offs / (n - 1), dtype=torch.float32))


def test_reproducible_under_seed_and_rank_streams_differ(ds):
    q = torch.tensor([0, 1, 2, 3, 4, 5, 6, 7, 8] * 4)
    t = torch.tensor([_bank(ds).episode_task[int(i)] for i in q])
    a = _bank(ds, seed=5, rank=0).sample(q, t)[1]
    b = _bank(ds, seed=5, rank=0).sample(q, t)[1]
    c = _bank(ds, seed=5, rank=1).sample(q, t)[1]
    d = _bank(ds, seed=6, rank=0).sample(q, t)[1]
    assert a == b
    assert a != c and a != d


def test_collate_pads_and_marks(ds):
    bank = _bank(ds, subsample="truncate")
    batch, eps = bank.sample(torch.tensor([0, 1]), torch.tensor([bank.episode_task[0], bank.episode_task[1]]))
    lens = [min(10, bank.episode_len[e]) for e in eps]
    m = max(lens)
    assert batch["observation.state"].shape == (2, m, 4)
    assert batch["observation.images.front"].shape == (2, m, 3, 16, 16)
    assert batch["prompt_is_pad"].sum(1).tolist() == [m - n for n in lens]
    assert batch["timestamps"][0, 1] == pytest.approx(1 / (bank.episode_len[eps[0]] - 1))


def test_single_episode_task_errors_or_falls_back(single):
    bank = PromptBank(single, ["observation.state"], [], seed=0, rank=0)
    with pytest.raises(PromptBankError, match="single episode.*allow_same_episode_prompt"):
        bank.sample_episode(0, bank.episode_task[0])
    ok = PromptBank(single, ["observation.state"], [], seed=0, rank=0, allow_same_episode=True)
    assert ok.sample_episode(1, ok.episode_task[1]) == 1


def test_unknown_task_and_missing_dataset_errors(ds, tmp_path):
    bank = _bank(ds)
    assert bank.task_index(" reach goal 2 ") == 2
    with pytest.raises(PromptBankError, match="no episode for task 'open the door'.*reach goal 0"):
        bank.task_index("open the door")
    with pytest.raises(PromptBankError, match="not on disk"):
        PromptBank.from_repo("local/none", tmp_path / "nothing", state_keys=["observation.state"], image_keys=[])
    with pytest.raises(PromptBankError, match="no feature"):
        PromptBank(ds, ["observation.environment_state"], [])


def test_subsample_indices():
    assert subsample_indices(5, 10).tolist() == [0, 1, 2, 3, 4]
    u = subsample_indices(100, 7, "uniform")
    assert len(u) == 7 and u[0] == 0 and u[-1] == 99 and np.all(np.diff(u) > 0)
    assert subsample_indices(100, 7, "truncate").tolist() == list(range(7))
    with pytest.raises(ValueError, match="uniform"):
        subsample_indices(100, 7, "random")
