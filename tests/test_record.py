"""Tests of ``lerobot-histat-record`` (lerobot_histat/datasets/recording/).

Most tests drive the recorder with a tiny fake env type (``histat_fake``: a point that must reach a goal,
following the shared env convention) and its scripted expert, so they run in seconds and do not depend
on a simulator. The last tests go through the real env configs (robosuite / ManiSkill), which are
dependencies: they fail, not skip, when those do not import.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from lerobot.envs.configs import EnvConfig

import lerobot_histat.envs  # noqa: F401  (registers the real env types the last tests use)
from lerobot_histat.datasets import recording as rec
from lerobot_histat.datasets.recording.cli import main as record_main

FAKE_TASKS = {
    "Reach-v0": ("move the dot to the goal", 2),
    "Push-v0": ("push the dot to the goal", 2),
    "Wide-v0": ("move the dot to the goal while ignoring the distractor", 4),
}
FAKE_ROBOTS = ("pointbot", "otherbot")
FAKE_CAMERAS = ("cam0", "cam1")


@EnvConfig.register_subclass("histat_fake")
@dataclass
class FakeEnvConfig(EnvConfig):
    task: str | None = "Reach-v0"
    fps: int = 10
    episode_length: int = 0  # 0 = 40 steps (derived, like the real configs do)
    obs_type: str = "state"
    camera_names: list[str] = field(default_factory=lambda: ["cam0"])
    observation_height: int = 16
    observation_width: int = 16
    use_depth: bool = False
    robot: str = "pointbot"
    step_sleep_s: float = 0.0  # slows the env down for the kill test

    def __post_init__(self):
        for name, value, choices in (
            ("task", self.task, FAKE_TASKS),
            ("robot", self.robot, FAKE_ROBOTS),
            ("obs_type", self.obs_type, ("state", "pixels_agent_pos")),
        ):
            if value not in choices:
                raise ValueError(f"unknown {name} {value!r}; valid choices: {', '.join(choices)}")
        for cam in self.camera_names:
            if cam not in FAKE_CAMERAS:
                raise ValueError(f"unknown camera {cam!r}; valid choices: {', '.join(FAKE_CAMERAS)}")
        if self.episode_length == 0:
            self.episode_length = 40

    @property
    def gym_kwargs(self) -> dict:
        return {}

    def make_single_env(self, render_mode=None):
        return FakeReachEnv(self)


class FakeReachEnv(gym.Env):
    """A dot at ``agent_pos`` moved by 2-d velocity actions; success within 0.05 of the goal."""

    def __init__(self, cfg: FakeEnvConfig):
        self.cfg = cfg
        self.task = cfg.task
        self.task_description = FAKE_TASKS[cfg.task][0]
        self.metadata = {"render_fps": cfg.fps}
        self.action_space = gym.spaces.Box(-1, 1, (2,), np.float32)
        self.pos = np.zeros(2, np.float32)
        self.goal = np.zeros(2, np.float32)

    def privileged_state(self):
        return {"pos": self.pos.copy(), "goal": self.goal.copy()}

    def _obs(self):
        env_state = np.concatenate([self.goal, np.full(FAKE_TASKS[self.task][1] - 2, 0.5, np.float32)])
        obs = {"agent_pos": self.pos.copy(), "environment_state": env_state.astype(np.float32)}
        if self.cfg.obs_type == "pixels_agent_pos":
            h, w = self.cfg.observation_height, self.cfg.observation_width
            pixels = {}
            for i, cam in enumerate(self.cfg.camera_names):
                img = np.zeros((h, w, 3), np.uint8)
                r = int(np.clip((self.pos[0] + 1) / 2 * (h - 1), 0, h - 1))
                c = int(np.clip((self.pos[1] + 1) / 2 * (w - 1), 0, w - 1))
                img[r, :, i % 3] = 255
                img[:, c, 2] = 200
                pixels[cam] = img
                if self.cfg.use_depth:
                    pixels[f"{cam}_depth"] = np.full((h, w, 1), 17 + r, np.uint8)
            obs["pixels"] = pixels
        return obs

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = self.np_random.uniform(-0.8, 0.8, 2).astype(np.float32)
        self.goal = self.np_random.uniform(-0.8, 0.8, 2).astype(np.float32)
        self.t = 0
        return self._obs(), {"is_success": False}

    def step(self, action):
        if self.cfg.step_sleep_s:
            time.sleep(self.cfg.step_sleep_s)
        self.pos = np.clip(self.pos + 0.1 * np.asarray(action, np.float32), -1, 1).astype(np.float32)
        self.t += 1
        success = bool(np.linalg.norm(self.pos - self.goal) < 0.05)
        return self._obs(), 0.0, success, self.t >= self.cfg.episode_length, {"is_success": success}


class FakeExpert:
    """Heads for the goal at a random speed; every third episode is 'lazy' (stands still and fails)."""

    def __init__(self, fail_after_episodes: int | None = None):
        self.fail_after = fail_after_episodes
        self.episodes = 0

    def reset(self, env, rng):
        self.episodes += 1
        if self.fail_after is not None and self.episodes > self.fail_after:
            raise RuntimeError("injected crash")
        self.lazy = self.episodes % 3 == 0
        self.speed = rng.uniform(0.5, 1.0)

    def act(self, env):
        s = env.privileged_state()
        if self.lazy:
            return np.zeros(2, np.float32)
        delta = (s["goal"] - s["pos"]) / 0.1
        return np.clip(delta, -self.speed, self.speed).astype(np.float32)


def fake_expert_factory(env_type, task):
    assert env_type == "histat_fake" and task in FAKE_TASKS
    return FakeExpert()


class SeededFakeExpert(FakeExpert):
    """Like FakeExpert, but whether it is lazy depends only on the seed (through ``rng``), not on how many
    episodes this instance ran: the same episodes in any worker. Logs ``<pid> <speed>`` per episode to
    ``log`` when given."""

    def __init__(self, log: Path | None = None):
        super().__init__()
        self.log = log

    def reset(self, env, rng):
        self.lazy = rng.uniform() < 0.3
        self.speed = rng.uniform(0.5, 1.0)
        if self.log is not None:
            with open(self.log, "a") as f:
                f.write(f"{os.getpid()} {self.speed}\n")


@dataclass
class SeededExperts:
    """A picklable expert factory (module-level class), for worker processes."""

    log: Path | None = None

    def __call__(self, env_type, task):
        assert env_type == "histat_fake" and task in FAKE_TASKS
        return SeededFakeExpert(self.log)


def make_cfg(root: Path, **kw) -> rec.RecordConfig:
    kw.setdefault("num_workers", 1)  # the in-process path; the parallel one has its own tests
    env_kw = {k.removeprefix("env_"): kw.pop(k) for k in list(kw) if k.startswith("env_") and k != "env_state_pad_to"}
    return rec.RecordConfig(env=FakeEnvConfig(**env_kw), root=str(root), repo_id="local/fake", **kw)


def load(root: Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("local/fake", root=root)


def tree_digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        h.update(str(p.relative_to(root)).encode())
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


def _cli_main() -> None:
    """Entry point of the subprocess in the kill test: the console script's entry with the fake expert."""
    from lerobot_histat.datasets.record import main

    main(expert_factory=fake_expert_factory)


# -- recording --------------------------------------------------------------------------------------------
def test_record_two_tasks_with_images_reads_back(tmp_path):
    root = tmp_path / "ds"
    cfg = make_cfg(root, num_episodes=3, extra_tasks=["Push-v0"], use_videos=False, seed=5,
                   env_obs_type="pixels_agent_pos", env_camera_names=["cam0", "cam1"], env_use_depth=True)
    reports = rec.record_dataset(cfg, expert_factory=fake_expert_factory)
    assert [r.recorded for r in reports] == [3, 3]
    assert sum(r.failures for r in reports) > 0, "the lazy expert episodes must have been discarded"

    ds = load(root)
    assert ds.num_episodes == 6 and ds.fps == 10
    keys = set(ds.features)
    for key in ("observation.state", "observation.environment_state", "action",
                "observation.images.cam0", "observation.images.cam1",
                "observation.images.cam0_depth", "observation.images.cam1_depth"):
        assert key in keys
    assert ds.meta.robot_type == "pointbot"
    assert ds.features["observation.state"]["shape"] == (2,)
    tasks = list(ds.meta.tasks.index)
    assert tasks == [FAKE_TASKS["Reach-v0"][0], FAKE_TASKS["Push-v0"][0]]
    task_idx = np.asarray(ds.hf_dataset["task_index"])
    ep_idx = np.asarray(ds.hf_dataset["episode_index"])
    assert set(task_idx[ep_idx < 3]) == {0} and set(task_idx[ep_idx >= 3]) == {1}

    # Frame 0 of each saved episode is the observation of env.reset(seed) for the recorded seed.
    side = json.loads((root / rec.SIDECAR).read_text())
    seeds = side["tasks"]["Reach-v0"]["successful_seeds"]
    assert len(seeds) == 3 and not set(seeds) & set(side["tasks"]["Reach-v0"].get("failed_seeds", []))
    env = FakeEnvConfig(obs_type="pixels_agent_pos", camera_names=["cam0", "cam1"], use_depth=True).make_single_env()
    for ep, seed in enumerate(seeds):
        obs, _ = env.reset(seed=seed)
        start = int(ds.meta.episodes[ep]["dataset_from_index"])
        item = ds[start]
        np.testing.assert_array_equal(item["observation.state"].numpy(), obs["agent_pos"])
        np.testing.assert_array_equal(item["observation.environment_state"].numpy(), obs["environment_state"])
        img = (item["observation.images.cam1"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        np.testing.assert_array_equal(img, obs["pixels"]["cam1"])
        depth = (item["observation.images.cam0_depth"].numpy() * 255).round().astype(np.uint8)
        assert depth.shape == (3, 16, 16) and (depth == obs["pixels"]["cam0_depth"][0, 0, 0]).all()
    # Every saved episode ends in success: the last stored state is within one step of the goal.
    last = ds[int(ds.meta.episodes[0]["dataset_to_index"]) - 1]
    goal = last["observation.environment_state"].numpy()[:2]
    assert np.linalg.norm(last["observation.state"].numpy() + 0.1 * last["action"].numpy() - goal) < 0.05


def test_record_videos_reads_back(tmp_path):
    root = tmp_path / "vid"
    cfg = make_cfg(root, num_episodes=2, use_videos=True, seed=1, env_obs_type="pixels_agent_pos",
                   env_observation_height=64, env_observation_width=64)
    rec.record_dataset(cfg, expert_factory=fake_expert_factory)
    ds = load(root)
    assert ds.num_episodes == 2
    assert ds.features["observation.images.cam0"]["dtype"] == "video"
    item = ds[len(ds) - 1]
    assert tuple(item["observation.images.cam0"].shape) == (3, 64, 64)
    assert sorted(p.name for p in (root / "videos" / "observation.images.cam0").glob("*/*.mp4"))


def test_existing_episodes_count_and_second_task_appends(tmp_path):
    root = tmp_path / "ds"
    rec.record_dataset(make_cfg(root, num_episodes=2), expert_factory=fake_expert_factory)
    # Same command again: nothing to do.
    again = rec.record_dataset(make_cfg(root, num_episodes=2), expert_factory=fake_expert_factory)
    assert again[0].existing == 2 and again[0].recorded == 0 and again[0].attempts == 0
    # A second task into the same root appends with a new task_index.
    rec.record_dataset(make_cfg(root, num_episodes=2, env_task="Push-v0"), expert_factory=fake_expert_factory)
    ds = load(root)
    assert ds.num_episodes == 4 and len(ds.meta.tasks) == 2
    assert sorted(set(np.asarray(ds.hf_dataset["task_index"]).tolist())) == [0, 1]


def test_resume_after_injected_crash_does_not_repeat_seeds(tmp_path):
    root = tmp_path / "ds"
    crashing = FakeExpert(fail_after_episodes=3)
    with pytest.raises(RuntimeError, match="injected crash"):
        rec.record_dataset(make_cfg(root, num_episodes=5), expert_factory=lambda *a: crashing)
    side = json.loads((root / rec.SIDECAR).read_text())["tasks"]["Reach-v0"]
    n_saved = len(side.get("successful_seeds", []))
    assert 1 <= n_saved <= 3 and load(root).num_episodes == n_saved
    tried_before = list(side["seeds_tried"])

    reports = rec.record_dataset(make_cfg(root, num_episodes=5), expert_factory=fake_expert_factory)
    assert reports[0].existing == n_saved and reports[0].total == 5
    side = json.loads((root / rec.SIDECAR).read_text())["tasks"]["Reach-v0"]
    assert side["seeds_tried"][: len(tried_before)] == tried_before
    assert len(set(side["seeds_tried"])) == len(side["seeds_tried"])
    ds = load(root)
    assert ds.num_episodes == 5 and len(ds) == int(ds.meta.episodes[4]["dataset_to_index"])


@pytest.mark.parametrize("num_workers", [1, 2], ids=["in process", "2 workers"])
def test_kill_9_mid_recording_then_resume(tmp_path, num_workers):
    """A real interruption: the CLI in a subprocess is SIGKILLed after >= 2 saved episodes."""
    import psutil

    root = tmp_path / "ds"
    args = ["--env.type=histat_fake", "--env.step_sleep_s=0.01", f"--root={root}", "--repo_id=local/fake",
            "--num_episodes=30", "--use_videos=false", f"--num_workers={num_workers}"]
    # ``python -c`` puts its working directory first on sys.path, so run it from this folder to import this
    # module (the package itself is installed in the environment).
    proc = subprocess.Popen([sys.executable, "-c", "import test_record; test_record._cli_main()", *args],
                            cwd=Path(__file__).parent, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env={**os.environ, "HF_HUB_OFFLINE": "1"})
    deadline = time.time() + 90
    try:
        while time.time() < deadline and proc.poll() is None:
            if len(list((root / "meta" / "episodes").glob("*/*.parquet"))) >= 3:
                break
            time.sleep(0.05)
        time.sleep(0.13)  # land somewhere inside a later episode (or its save)
        assert proc.poll() is None, proc.stderr.read().decode()[-3000:]
        workers = psutil.Process(proc.pid).children(recursive=True)
        assert len(workers) >= num_workers - 1 + (num_workers > 1)  # spawn: a resource tracker + the workers
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    _gone, alive = psutil.wait_procs(workers, timeout=15)
    assert not alive, f"worker processes outlived the killed recorder: {alive}"
    info = json.loads((root / "meta" / "info.json").read_text())
    assert 2 <= info["total_episodes"] < 30

    reports = rec.record_dataset(make_cfg(root, num_episodes=6, num_workers=num_workers),
                                 expert_factory=fake_expert_factory)
    assert reports[0].total >= 6
    ds = load(root)
    assert ds.num_episodes == reports[0].total
    assert len(ds) == int(ds.meta.episodes[ds.num_episodes - 1]["dataset_to_index"])
    assert np.asarray(ds.hf_dataset["episode_index"]).max() == ds.num_episodes - 1
    side = json.loads((root / rec.SIDECAR).read_text())["tasks"]["Reach-v0"]
    assert len(set(side["seeds_tried"])) == len(side["seeds_tried"])


def test_workers_record_the_same_episodes_in_the_same_order(tmp_path):
    """--num_workers=2: rollouts run in other processes, and the dataset (episodes, order, values, seeds
    saved or failed) is the one the in-process path records, for an expert deterministic given the seed."""
    log = tmp_path / "rollouts.txt"
    runs = {}
    for n in (1, 2):
        root = tmp_path / f"w{n}"
        cfg = make_cfg(root, num_episodes=4, extra_tasks=["Push-v0"], use_videos=False, seed=3, num_workers=n)
        reports = rec.record_dataset(cfg, expert_factory=SeededExperts(log if n == 2 else None))
        assert [r.recorded for r in reports] == [4, 4]
        runs[n] = (reports, load(root), json.loads((root / rec.SIDECAR).read_text())["tasks"])
    (r1, ds1, side1), (r2, ds2, side2) = runs[1], runs[2]
    assert sum(r.failures for r in r1) > 0, "some seeds must fail, or the order test is weak"
    assert [(r.attempts, r.failures, r.frames) for r in r2] == [(r.attempts, r.failures, r.frames) for r in r1]
    assert ds2.num_episodes == ds1.num_episodes == 8
    for c in ds1.hf_dataset.column_names:
        np.testing.assert_array_equal(np.asarray(ds2.hf_dataset[c]), np.asarray(ds1.hf_dataset[c]), err_msg=c)
    assert list(ds2.meta.tasks.index) == list(ds1.meta.tasks.index)
    for task in ("Reach-v0", "Push-v0"):
        for key in ("successful_seeds", "failed_seeds"):
            assert side2[task][key] == side1[task][key], (task, key)
        # in-flight rollouts beyond the 4 episodes were dropped: their seeds stay tried, never reused
        tried1, tried2 = side1[task]["seeds_tried"], side2[task]["seeds_tried"]
        assert tried2[: len(tried1)] == tried1 and len(set(tried2)) == len(tried2)
    pids = {int(line.split()[0]) for line in log.read_text().splitlines()}
    assert pids and os.getpid() not in pids, "the rollouts must run in worker processes"
    assert len(pids) <= 2


def test_action_noise_perturbs_the_executed_arm_action_and_records_the_clean_one(tmp_path):
    """--action_noise (DART): the env receives the expert's action plus noise on every dimension but the last
    (the gripper's place), the dataset keeps the expert's action. The fake env moves the dot by 0.1 x the
    executed action, so the state's steps tell what was executed."""
    moved = {}
    for noise in (0.0, 0.3):
        root = tmp_path / f"noise{noise}"
        cfg = make_cfg(root, num_episodes=3, use_videos=False, seed=3, action_noise=noise)
        rec.record_dataset(cfg, expert_factory=SeededExperts())
        ds = load(root).hf_dataset
        pos = np.stack([np.asarray(p) for p in ds["observation.state"]])
        act = np.stack([np.asarray(a) for a in ds["action"]])
        same_episode = np.asarray(ds["episode_index"])[1:] == np.asarray(ds["episode_index"])[:-1]
        moved[noise] = (pos[1:] - pos[:-1])[same_episode] - 0.1 * act[:-1][same_episode]
    np.testing.assert_allclose(moved[0.0], 0.0, atol=1e-6)
    np.testing.assert_allclose(moved[0.3][:, -1], 0.0, atol=1e-6)  # the last dimension: never perturbed
    assert np.abs(moved[0.3][:, 0]).mean() > 0.01  # 0.1 x N(0, 0.3): mean |.| about 0.024
    with pytest.raises(ValueError, match="--action_noise"):
        make_cfg(tmp_path / "bad", action_noise=-0.1)


class LeavingExpert(SeededFakeExpert):
    """Reaches the goal, then walks away from it: a place that comes undone after the first success."""

    def act(self, env):
        s = env.privileged_state()
        if np.linalg.norm(s["pos"] - s["goal"]) < 0.05:
            self.left = True
        if getattr(self, "left", False):
            return np.ones(2, np.float32)
        return super().act(env)

    def reset(self, env, rng):
        super().reset(env, rng)
        self.lazy, self.left = False, False


def leaving_expert_factory(env_type, task):
    return LeavingExpert()


def test_after_success_steps_records_what_the_expert_does_after_the_first_success(tmp_path):
    """--after_success_steps=N: each episode goes on N steps after the env's first success (a place task's
    release and back-off) and is kept only if it still succeeds at its last step."""
    lengths = {}
    for after in (0, 5):
        root = tmp_path / f"after{after}"
        rec.record_dataset(make_cfg(root, num_episodes=3, use_videos=False, seed=3, after_success_steps=after),
                           expert_factory=SeededExperts())
        lengths[after] = [int(n) for n in load(root).meta.episodes["length"]]
    assert lengths[5] == [n + 5 for n in lengths[0]]  # the same seeds, each 5 frames longer

    root = tmp_path / "leaving"
    reports = rec.record_dataset(make_cfg(root, num_episodes=2, use_videos=False, max_attempts=4,
                                          after_success_steps=3), expert_factory=leaving_expert_factory)
    assert reports[0].recorded == 0 and reports[0].failures == 4  # each succeeded once, then undid it
    reports = rec.record_dataset(make_cfg(tmp_path / "leaving0", num_episodes=2, use_videos=False),
                                 expert_factory=leaving_expert_factory)
    assert reports[0].recorded == 2  # ending at the first success, the same expert's episodes are kept
    with pytest.raises(ValueError, match="--after_success_steps"):
        make_cfg(tmp_path / "bad", after_success_steps=-1)


def test_unpicklable_expert_factory_falls_back_to_one_worker(tmp_path, caplog):
    expert = SeededFakeExpert(tmp_path / "rollouts.txt")
    reports = rec.record_dataset(make_cfg(tmp_path / "ds", num_episodes=2, num_workers=2),
                                 expert_factory=lambda *a: expert)
    assert reports[0].recorded == 2
    assert "cannot be pickled" in caplog.text
    pids = {int(line.split()[0]) for line in (tmp_path / "rollouts.txt").read_text().splitlines()}
    assert pids == {os.getpid()}


def test_repair_rolls_back_info_written_ahead(tmp_path):
    """The narrow window where info.json counts an episode whose metadata row never got written."""
    root = tmp_path / "ds"
    rec.record_dataset(make_cfg(root, num_episodes=2), expert_factory=fake_expert_factory)
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    good = dict(info)
    info["total_episodes"] += 1
    info["total_frames"] += 17
    info_path.write_text(json.dumps(info))
    (root / "meta" / "episodes" / "chunk-000" / "file-099.parquet").write_bytes(b"PAR1 truncated")
    actions = rec.recover_interrupted(root)
    assert any("rolled info.json back" in a for a in actions)
    assert any("unreadable episode metadata" in a for a in actions)
    repaired = json.loads(info_path.read_text())
    assert repaired["total_episodes"] == good["total_episodes"] and repaired["total_frames"] == good["total_frames"]
    assert list((root / rec.INTERRUPTED_DIR).rglob("file-099.parquet")), "the broken file is set aside, not deleted"
    assert load(root).num_episodes == 2
    assert rec.recover_interrupted(root) == []


def test_recording_writes_lerobots_metadata_atomically(tmp_path, monkeypatch):
    """LeRobot rewrites info.json/stats.json in place after each episode (a kill -9 then leaves an empty
    info.json, as CI once saw in the kill test above); the recorder routes those writes through tmp + rename."""
    from lerobot.datasets import io_utils

    from lerobot_histat import compat

    written, lerobots = [], io_utils.write_json
    atomic = compat.write_json_atomically
    monkeypatch.setattr(compat, "write_json_atomically",
                        lambda data, fpath: (written.append(Path(fpath).name), atomic(data, fpath)))
    root = tmp_path / "ds"
    rec.record_dataset(make_cfg(root, num_episodes=2, use_videos=False), expert_factory=fake_expert_factory)
    assert written.count("info.json") >= 2 and "stats.json" in written, written
    assert io_utils.write_json is lerobots, "LeRobot's writer is put back after the recording"
    assert load(root).num_episodes == 2


def test_root_with_truncated_info_json_is_refused_untouched(tmp_path):
    root = tmp_path / "ds"
    rec.record_dataset(make_cfg(root, num_episodes=1), expert_factory=fake_expert_factory)
    (root / "meta" / "info.json").write_text("")
    before = tree_digest(root)
    with pytest.raises(rec.DatasetMismatchError, match="info.json is not valid JSON.*new --root"):
        rec.record_dataset(make_cfg(root, num_episodes=2), expert_factory=fake_expert_factory)
    assert tree_digest(root) == before


# -- bad input ---------------------------------------------------------------------------------------------
def test_root_with_different_dataset_is_refused_untouched(tmp_path):
    root = tmp_path / "ds"
    rec.record_dataset(make_cfg(root, num_episodes=1), expert_factory=fake_expert_factory)
    before = tree_digest(root)
    with pytest.raises(rec.DatasetMismatchError, match="robot_type"):
        rec.record_dataset(make_cfg(root, num_episodes=2, env_robot="otherbot"), expert_factory=fake_expert_factory)
    with pytest.raises(rec.DatasetMismatchError, match="observation.images.cam0"):
        rec.record_dataset(make_cfg(root, num_episodes=2, env_obs_type="pixels_agent_pos"),
                           expert_factory=fake_expert_factory)
    with pytest.raises(rec.DatasetMismatchError, match="fps"):
        rec.record_dataset(make_cfg(root, num_episodes=2, env_fps=20), expert_factory=fake_expert_factory)
    assert tree_digest(root) == before


def test_non_dataset_folder_is_refused_untouched(tmp_path):
    root = tmp_path / "stuff"
    root.mkdir()
    (root / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="holds no LeRobotDataset"):
        rec.record_dataset(make_cfg(root, num_episodes=1), expert_factory=fake_expert_factory)
    assert [p.name for p in root.iterdir()] == ["notes.txt"]


def test_tasks_with_different_features_need_padding(tmp_path):
    root = tmp_path / "ds"
    with pytest.raises(rec.DatasetMismatchError, match="env_state_pad_to"):
        rec.record_dataset(make_cfg(root, num_episodes=1, extra_tasks=["Wide-v0"]), expert_factory=fake_expert_factory)
    assert not root.exists()
    rec.record_dataset(make_cfg(root, num_episodes=1, extra_tasks=["Wide-v0"], env_state_pad_to=4),
                       expert_factory=fake_expert_factory)
    ds = load(root)
    assert ds.features["observation.environment_state"]["shape"] == (4,)
    es = np.stack(ds.hf_dataset["observation.environment_state"])
    ep = np.asarray(ds.hf_dataset["episode_index"])
    assert (es[ep == 0, 2:] == 0).all() and (es[ep == 1, 2:] == 0.5).all()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--env.task=Nope-v0"], "valid choices: Reach-v0"),
        (["--env.robot=R2D2"], "valid choices: pointbot"),
        (["--env.camera_names=[cam9]"], "unknown camera 'cam9'"),
        (["--extra_tasks=[Nope-v0]"], "unknown task 'Nope-v0'"),
    ],
)
def test_cli_bad_env_options_fail_clearly_and_write_nothing(tmp_path, monkeypatch, capsys, argv, message):
    root = tmp_path / "ds"
    monkeypatch.setattr(sys, "argv", ["lerobot-histat-record", "--env.type=histat_fake", f"--root={root}", *argv])
    with pytest.raises((ValueError, SystemExit)) as err:
        record_main(expert_factory=fake_expert_factory)
    text = str(err.value) + capsys.readouterr().err
    assert message in text
    assert not root.exists()


def _real_env_config(env_type: str):
    return EnvConfig.get_choice_class(env_type)


@pytest.mark.parametrize(
    "env_type, kwargs, message",
    [
        ("robosuite", {"task": "NoSuchTask"}, "valid"),
        ("robosuite", {"robot": "R2D2"}, "valid"),
        ("robosuite", {"obs_type": "pixels_agent_pos", "camera_names": ["no_such_cam"]}, "valid"),
        ("maniskill", {"task": "NoSuchTask-v1"}, "valid choices"),
        ("maniskill", {"obs_type": "pixels_agent_pos", "camera_names": ["no_such_cam"]}, "valid choices"),
    ],
)
def test_real_env_configs_reject_bad_options(env_type, kwargs, message):
    cls = _real_env_config(env_type)
    with pytest.raises(ValueError, match=message):
        cls(**kwargs)


def test_compaction_keeps_values_and_survives_interruption(tmp_path):
    root = tmp_path / "ds"
    cfg = make_cfg(root, num_episodes=3, extra_tasks=["Push-v0"], compact=False, use_videos=True,
                   env_obs_type="pixels_agent_pos", env_observation_height=64, env_observation_width=64)
    rec.record_dataset(cfg, expert_factory=fake_expert_factory)
    assert rec.data_file_count(root) == 6
    before = load(root)
    cols = ["observation.state", "observation.environment_state", "action", "episode_index", "task_index", "index"]
    want = {c: np.asarray(before.hf_dataset[c]) for c in cols}
    frames = [before[i]["observation.images.cam0"].numpy() for i in (0, len(before) - 1)]
    sidecar = (root / rec.SIDECAR).read_text()

    assert rec.compact_dataset(root)
    assert rec.data_file_count(root) == 1
    assert len(list((root / "videos" / "observation.images.cam0").glob("*/*.mp4"))) == 1
    after = load(root)
    assert after.num_episodes == 6 and list(after.meta.tasks.index) == list(before.meta.tasks.index)
    for c in cols:
        np.testing.assert_array_equal(np.asarray(after.hf_dataset[c]), want[c])
    for i, f in zip((0, len(after) - 1), frames):
        np.testing.assert_allclose(after[i]["observation.images.cam0"].numpy(), f, atol=1e-6)
    assert (root / rec.SIDECAR).read_text() == sidecar
    assert not rec.compact_dataset(root), "nothing left to compact"

    # A compaction killed between its two renames: the next run puts the dataset back and goes on.
    tmp, old = rec.compaction_paths(root)
    os.replace(root, old)
    tmp.mkdir()
    reports = rec.record_dataset(make_cfg(root, num_episodes=4, extra_tasks=["Push-v0"], use_videos=True,
                                          env_obs_type="pixels_agent_pos", env_observation_height=64,
                                          env_observation_width=64), expert_factory=fake_expert_factory)
    assert [r.total for r in reports] == [4, 4] and not old.exists() and not tmp.exists()
    assert load(root).num_episodes == 8 and rec.data_file_count(root) == 1


def _unpacked(root: Path, num_episodes: int, use_videos: bool, camera: bool | None = None) -> Path:
    camera = use_videos if camera is None else camera
    cfg = make_cfg(root, num_episodes=num_episodes, extra_tasks=["Push-v0"], compact=False, use_videos=use_videos,
                   env_obs_type="pixels_agent_pos" if camera else "state", env_observation_height=64,
                   env_observation_width=64)
    rec.record_dataset(cfg, expert_factory=fake_expert_factory)
    assert rec.data_file_count(root) == 2 * num_episodes
    return root


@pytest.mark.parametrize("use_videos", [True, False], ids=["camera as video", "camera as parquet images"])
def test_packing_matches_lerobot_aggregate_datasets(tmp_path, use_videos):
    """Our packer writes what LeRobot's aggregate_datasets writes: the same frames, episodes and video clips."""
    from lerobot.datasets.aggregate import aggregate_datasets

    from lerobot_histat.datasets.recording.packing import check_packed, pack_dataset

    src = _unpacked(tmp_path / "src", 3, use_videos=use_videos, camera=True)
    theirs, ours = tmp_path / "theirs", tmp_path / "ours"
    aggregate_datasets(["local/fake"], "local/fake", roots=[src], aggr_root=theirs)
    pack_dataset(src, ours)
    check_packed(ours)
    a, b = load(theirs), load(ours)
    assert (len(a), a.num_episodes) == (len(b), b.num_episodes) == (len(load(src)), 6)
    for c in a.hf_dataset.column_names:
        if a.features[c]["dtype"] != "image":  # images: compared decoded, below
            np.testing.assert_array_equal(np.asarray(b.hf_dataset[c]), np.asarray(a.hf_dataset[c]), err_msg=c)
    for c in a.meta.episodes.column_names:
        if not c.startswith("meta/episodes/"):  # which metadata file a row sits in: not compared
            assert b.meta.episodes[c] == a.meta.episodes[c], c
    mp4s = [len(list((d / "videos").rglob("*.mp4"))) for d in (ours, theirs)]
    assert mp4s == [int(use_videos)] * 2
    for i in (0, len(a) // 2, len(a) - 1):  # frames decoded from the packed video at the new offsets
        np.testing.assert_allclose(b[i]["observation.images.cam0"].numpy(), a[i]["observation.images.cam0"].numpy(),
                                   atol=1e-6)


def test_packing_writes_each_file_once_whatever_the_number_of_episodes(tmp_path, monkeypatch):
    """The bug: compaction through aggregate_datasets rewrote the growing packed file once per source file
    (O(N^2): 322 s of the 800-episode demo recording). Now the files written do not grow with N."""
    import pyarrow.parquet as pq

    from lerobot_histat.datasets.recording.packing import pack_dataset

    opened = []
    real = pq.ParquetWriter.__init__

    def counting(self, where, *args, **kwargs):
        opened.append(str(where))
        real(self, where, *args, **kwargs)

    writes = {}
    for n in (2, 6):
        src = _unpacked(tmp_path / f"src{n}", n, use_videos=False)
        opened.clear()
        monkeypatch.setattr(pq.ParquetWriter, "__init__", counting)
        assert rec.compact_dataset(src)
        monkeypatch.setattr(pq.ParquetWriter, "__init__", real)
        writes[n] = sorted(Path(p).relative_to(src.parent / f".{src.name}.compacting").as_posix() for p in opened)
        assert load(src).num_episodes == 2 * n and rec.data_file_count(src) == 1
    assert writes[2] == writes[6] == ["data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet"]
    with pytest.raises(FileExistsError, match="new folder"):
        pack_dataset(tmp_path / "src2", tmp_path / "src6")


def test_compaction_refuses_inconsistent_files_and_keeps_the_original(tmp_path, monkeypatch):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from lerobot_histat.datasets.recording import packing

    src = _unpacked(tmp_path / "src", 2, use_videos=False)
    digest = tree_digest(src)
    real = packing._pack_data

    def dropping_a_frame(root, out, info, episodes):
        episodes = real(root, out, info, episodes)
        path = out / "data" / "chunk-000" / "file-000.parquet"
        table = pq.read_table(path)
        pq.write_table(pa.concat_tables([table.slice(0, 3), table.slice(4)]), path)
        return episodes

    monkeypatch.setattr(packing, "_pack_data", dropping_a_frame)
    with pytest.raises(RuntimeError, match="original is kept unchanged.*frame indices"):
        rec.compact_dataset(src)
    assert tree_digest(src) == digest and not rec.compaction_paths(src)[0].exists()


def _record_real(tmp_path, env_type: str, **env_kw):
    cls = _real_env_config(env_type)
    root = tmp_path / env_type
    cfg = rec.RecordConfig(env=cls(**env_kw), root=str(root), repo_id="local/fake", num_episodes=1, seed=0,
                           use_videos=False)
    reports = rec.record_dataset(cfg)
    return cfg, reports, load(root)


def test_real_robosuite_lift_state_recording(tmp_path):
    cfg, reports, ds = _record_real(tmp_path, "robosuite", task="Lift", obs_type="state")
    assert reports[0].recorded == 1 and ds.num_episodes == 1
    assert ds.fps == cfg.env.fps and ds.meta.robot_type == "Panda"
    assert ds.features["observation.state"]["shape"] == cfg.env.features["agent_pos"].shape
    assert ds.features["observation.environment_state"]["shape"] == cfg.env.features["environment_state"].shape
    assert ds.features["action"]["shape"] == (7,)
    from lerobot_histat.envs.robosuite import TASK_DESCRIPTIONS

    assert list(ds.meta.tasks.index) == [TASK_DESCRIPTIONS["Lift"]]
    # the stored episode ends in success: by the last stored frame (one step before success) the cube
    # (environment_state[:3] is its position) has left the table
    es = np.stack(ds.hf_dataset["observation.environment_state"])
    assert es[-1, 2] > es[0, 2] + 0.002


@pytest.mark.slow
def test_real_maniskill_two_tasks_with_camera(tmp_path):
    cfg, reports, ds = _record_real(tmp_path, "maniskill", task="PickCube-v1", obs_type="pixels_agent_pos",
                                    camera_names=["base_camera"])
    assert ds.features["observation.images.base_camera"]["shape"] == (64, 64, 3)
    root = tmp_path / "maniskill"
    cls = _real_env_config("maniskill")
    more = rec.RecordConfig(env=cls(task="PushCube-v1", obs_type="pixels_agent_pos", camera_names=["base_camera"]),
                            root=str(root), repo_id="local/fake", num_episodes=1, use_videos=False)
    rec.record_dataset(more)
    assert load(root).num_episodes == 2 and len(load(root).meta.tasks) == 2
