"""Prompting a trained icrt_histat checkpoint with demonstrations it never saw (``ICRTHistatPolicy.use_prompts``,
``lerobot-eval --policy.prompt_dataset_root=...``), and the errors when a prompt option cannot be honoured.

The checkpoint is tiny (d_model 32, one layer, untrained) and has ManiSkill CubeToZone's feature shapes
(``observation.state`` 16, ``observation.environment_state`` 48, ``action`` 7), trained-on tasks "reach goal 0"
and "reach goal 1"; the foreign datasets hold tasks it never saw.
"""

from __future__ import annotations

import json
import subprocess

import pytest
import torch

import lerobot_histat.tokenizers  # noqa: F401  (registers tokenizer choices)
from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot_histat.datasets.prompt_bank import PromptBankError, subsample_indices
from lerobot_histat.policies.icrt_histat import ICRTHistatConfig, ICRTHistatPolicy, use_prompts
from lerobot_histat.datasets.synthetic import write_synthetic_dataset, write_task_dataset

STATE, ENV = "observation.state", "observation.environment_state"
DIMS = dict(state_dim=16, env_state_dim=48, action_dim=7, camera=None)
CUBE_TASK = "put the red cube in the white zone"  # CubeToZone-red-white-v1, a held-out pair


def _cfg(**kw) -> ICRTHistatConfig:
    base = dict(device="cpu", n_query_steps=4, chunk_size=4, n_action_steps=2, max_prompt_steps=8, max_seq_len=32,
                d_model=32, n_layers=1, n_heads=2, state_hidden_dim=32, image_feature_dim=16,
                action_proj_hidden_dim=32, head_hidden_dim=32, prompt_library_episodes_per_task=1)
    base.update(kw)
    return ICRTHistatConfig(**base)


def _save(ds, cfg, path):
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    for part in (policy, pre, post):
        part.save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    base = tmp_path_factory.mktemp("user_prompts")
    train = write_synthetic_dataset(base / "train", "local/up_train", n_tasks=2, episodes_per_task=2, episode_len=12,
                                    seed=0, **DIMS)
    return {
        "base": base,
        "train": train,
        "ckpt": _save(train, _cfg(), base / "ckpt"),
        # Same features, other demonstrations: "reach goal 2" is a task the checkpoint never saw.
        "foreign": write_synthetic_dataset(base / "foreign", "local/up_foreign", n_tasks=3, episodes_per_task=2,
                                           episode_len=(10, 14), seed=7, **DIMS),
    }


def _load(ckpt, **overrides):
    """As lerobot-eval loads a checkpoint: its config.json with CLI overrides, the policy, its processors."""
    cfg = PreTrainedConfig.from_pretrained(ckpt)
    for k, v in overrides.items():
        setattr(cfg, k, v)
    cfg.pretrained_path = ckpt
    policy = ICRTHistatPolicy.from_pretrained(ckpt, config=cfg)
    pre, _ = make_pre_post_processors(cfg, pretrained_path=str(ckpt))
    return policy, pre


def _obs(task: str, t: int = 0) -> dict:
    g = torch.Generator().manual_seed(t)
    return {STATE: torch.randn(1, 16, generator=g), ENV: torch.randn(1, 48, generator=g), "task": [task]}


def _rollout(policy, pre, task: str, steps: int = 3) -> torch.Tensor:
    policy.reset()
    return torch.stack([policy.select_action(pre(_obs(task, t))) for t in range(steps)])


def test_foreign_prompts_replace_the_checkpoints(data):
    policy, pre = _load(data["ckpt"])
    with pytest.raises(PromptBankError, match="no episode for task 'reach goal 2'.*--policy.prompt_dataset_root"):
        _rollout(policy, pre, "reach goal 2")  # the checkpoint's own library lacks it
    foreign = data["foreign"]
    lib = policy.use_prompts(foreign.root)  # a folder: opened locally
    assert policy.prompt_library is lib
    # The first episode of every task of the foreign dataset (prompt_library_episodes_per_task=1).
    eps = foreign.meta.episodes.with_format("numpy")
    first = {}
    for e, tasks in zip(eps["episode_index"], eps["tasks"], strict=True):
        first.setdefault(str(tasks[0]), int(e))
    assert dict(zip(lib.tasks, lib.episodes, strict=True)) == first
    # Normalised with the checkpoint's statistics, as its pre-processor normalises a frame of that episode.
    e = lib.episodes[lib.tasks.index("reach goal 2")]
    offsets = subsample_indices(int(eps["length"][e]), 8, "uniform")  # max_prompt_steps=8
    cols = foreign.hf_dataset.with_format("torch")[[int(eps["dataset_from_index"][e]) + int(o) for o in offsets]]
    want = pre({STATE: cols[STATE], ENV: cols[ENV], "action": cols["action"]})
    row, m = lib.tasks.index("reach goal 2"), len(offsets)
    for key in (STATE, ENV, "action"):
        torch.testing.assert_close(lib.tensors[f"prompt.{key}"][row, :m], want[key])
    assert not torch.allclose(lib.tensors["prompt.action"][row, :m], cols["action"])  # really normalised
    # The rollout reads the foreign demonstration: the same actions as when the pre-processor itself carries it.
    acts = _rollout(policy, pre, "reach goal 2")
    ref, ref_pre = _load(data["ckpt"])
    use_prompts(ref_pre, dataset=LeRobotDataset(foreign.repo_id, root=foreign.root), episodes=[e])
    torch.testing.assert_close(_rollout(ref, ref_pre, "reach goal 2"), acts, atol=1e-6, rtol=0)
    # prompt_episode chooses the foreign episode; an opened dataset works as well as a folder.
    other = [int(x) for x, t in zip(eps["episode_index"], eps["tasks"], strict=True)
             if str(t[0]) == "reach goal 2" and int(x) != e][0]
    policy.config.prompt_episode = other
    assert policy.use_prompts(LeRobotDataset(foreign.repo_id, root=foreign.root)).episodes == [other]
    assert not torch.allclose(_rollout(policy, pre, "reach goal 2"), acts)


def test_task_missing_from_the_foreign_dataset_names_the_fix(data):
    policy, pre = _load(data["ckpt"])
    policy.use_prompts(data["foreign"].root)
    with pytest.raises(PromptBankError) as err:
        _rollout(policy, pre, "open the fridge")
    msg = str(err.value)
    assert "no episode for task 'open the fridge'" in msg and "reach goal 2" in msg, msg
    assert "--policy.prompt_dataset_root" in msg and "use_prompts" in msg, msg
    # An episode the dataset does not have.
    with pytest.raises(PromptBankError, match=r"episode\(s\) \[99\] are not in the prompt dataset"):
        policy.use_prompts(data["foreign"].root, episodes=[99])


def test_prompt_features_of_the_wrong_shape(data):
    policy, _ = _load(data["ckpt"])
    base = data["base"]
    bad_action = write_synthetic_dataset(base / "a6", "local/a6", n_tasks=1, episodes_per_task=1, episode_len=4,
                                         **{**DIMS, "action_dim": 6})
    with pytest.raises(PromptBankError, match=r"'action' has shape \(6,\) but the checkpoint was trained with \(7,\)"
                                              r".*record them in that env"):
        policy.use_prompts(bad_action.root)
    bad_state = write_synthetic_dataset(base / "s15", "local/s15", n_tasks=1, episodes_per_task=1, episode_len=4,
                                        **{**DIMS, "state_dim": 15})
    with pytest.raises(PromptBankError, match=r"'observation.state' has shape \(15,\).*\(16,\)"):
        policy.use_prompts(bad_state.root)
    no_env = write_synthetic_dataset(base / "noenv", "local/noenv", n_tasks=1, episodes_per_task=1, episode_len=4,
                                     **{**DIMS, "env_state_dim": 0})
    with pytest.raises(PromptBankError, match=r"no feature 'observation.environment_state'"):
        policy.use_prompts(no_env.root)
    assert policy.prompt_library is None  # nothing half-set after a refusal


def test_prompt_options_through_the_config(data, tmp_path):
    """What lerobot-eval does: from_pretrained with the checkpoint's config plus CLI overrides."""
    with pytest.raises(PromptBankError, match=r"--policy.prompt_dataset_root=/no/such/folder.*does not exist.*"
                                              r"--policy.prompt_dataset_root"):
        _load(data["ckpt"], prompt_dataset_root="/no/such/folder")
    (tmp_path / "empty").mkdir()
    with pytest.raises(PromptBankError, match="is not a LeRobotDataset"):
        _load(data["ckpt"], prompt_dataset_root=str(tmp_path / "empty"))
    with pytest.raises(PromptBankError, match=r"--policy.prompt_episode=99 is not an episode of the prompt dataset"):
        _load(data["ckpt"], prompt_dataset_root=str(data["foreign"].root), prompt_episode=99)
    # Unchanged options: the checkpoint's own prompts, no dataset read.
    policy, _ = _load(data["ckpt"])
    assert policy.prompt_library is None
    # A foreign root: its prompts.
    policy, pre = _load(data["ckpt"], prompt_dataset_root=str(data["foreign"].root))
    assert "reach goal 2" in policy.prompt_library.tasks
    assert _rollout(policy, pre, "reach goal 2").shape == (3, 1, 7)
    # Cutting prompts differently re-reads them from the (training) dataset instead of being ignored.
    policy, _ = _load(data["ckpt"], max_prompt_steps=5)
    assert policy.prompt_library.tensors["prompt.action"].shape[1] == 5
    # A new prompt_episode is read from the prompt dataset when it is on disk.
    policy, _ = _load(data["ckpt"], prompt_episode=3)
    assert policy.prompt_library.episodes == [3]


def test_policy_without_prompts_refuses_prompt_options(data):
    ckpt = _save(data["train"], _cfg(use_prompt=False), data["base"] / "bc")
    policy, _ = _load(ckpt)
    with pytest.raises(PromptBankError, match="use_prompt=false"):
        policy.use_prompts(data["foreign"].root)
    with pytest.raises(PromptBankError, match=r"--policy.prompt_dataset_root=.*use_prompt=false.*cannot be honoured"):
        _load(ckpt, prompt_dataset_root=str(data["foreign"].root))
    with pytest.raises(PromptBankError, match=r"--policy.prompt_sampling=random.*cannot be honoured"):
        _load(ckpt, prompt_sampling="random")
    with pytest.raises(ValueError, match=r"--policy.prompt_task=.*use_prompt=false"):
        _cfg(use_prompt=False, prompt_task="reach goal 0")


def test_policy_built_without_a_checkpoint_needs_its_preprocessor(data):
    cfg = _cfg()
    policy = make_policy(cfg, ds_meta=data["train"].meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=data["train"].meta.stats)
    with pytest.raises(PromptBankError, match="preprocessor="):
        policy.use_prompts(data["foreign"].root)
    policy.use_prompts(data["foreign"].root, preprocessor=pre)
    assert _rollout(policy, pre, "reach goal 2").shape == (3, 1, 7)


def test_lerobot_eval_takes_the_prompt_from_a_foreign_dataset(data):
    """The real lerobot-eval CLI on ManiSkill CubeToZone-red-white-v1 (a task the checkpoint never saw): with
    --policy.prompt_dataset_root at a dataset of that task it evaluates; pointing it at a folder that does not
    exist is an error that reaches the user. The two runs go side by side; ~50 s on 2 idle CPU cores, mostly
    interpreter start-up and the first ManiSkill render (~16 s of shader compilation on the CPU)."""
    from _integration_common import VENV_BIN, subprocess_env

    base = data["base"]
    prompts = write_task_dataset(base / "cube_prompts", "local/cube_prompts", [CUBE_TASK], episodes_per_task=1,
                                 episode_len=10, seed=3, **DIMS)
    args = [str(VENV_BIN / "lerobot-eval"), f"--policy.path={data['ckpt']}", "--policy.device=cpu",
            "--env.type=maniskill", "--env.task=CubeToZone-red-white-v1", "--env.obs_type=state",
            "--env.episode_length=6", "--eval.n_episodes=1", "--eval.batch_size=1", "--eval.use_async_envs=false"]
    env = subprocess_env(MUJOCO_GL="egl")

    def start(out, *extra):
        return subprocess.Popen([*args, f"--output_dir={out}", *extra], stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True, env=env)

    # Both at once (one CPU thread each): the failing one stops before any rollout.
    missing = start(base / "eval_missing", "--policy.prompt_dataset_root=/no/such/prompts")
    ok = start(base / "eval_ok", f"--policy.prompt_dataset_root={prompts.root}")
    try:
        log = missing.communicate(timeout=600)[0]
        assert missing.returncode != 0, log[-3000:]
        assert "PromptBankError" in log and "--policy.prompt_dataset_root=/no/such/prompts" in log, log[-3000:]
        assert "does not exist" in log, log[-3000:]
        log = ok.communicate(timeout=600)[0]
        assert ok.returncode == 0, log[-6000:]
    finally:
        for proc in (missing, ok):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    info = json.loads((base / "eval_ok" / "eval_info.json").read_text())
    from _integration_common import check_eval_info

    assert check_eval_info(info, 1) == [False]  # an untrained checkpoint in 6 steps places no cube
    (video,) = (base / "eval_ok").rglob("*.mp4")
    import av

    with av.open(str(video)) as container:
        frames = sum(1 for _ in container.decode(video=0))
    assert frames == 6, frames  # LeRobot keeps done_index + 1 frames: 6 for the 6-step episode
    # The prompt came from the foreign dataset (the checkpoint's own library has no demonstration of this task).
    assert f"demonstrations of ['{CUBE_TASK}'] from prompt dataset" in log and str(prompts.root) in log, log[-3000:]
