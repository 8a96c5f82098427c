"""``lerobot-histat-record``: record scripted-expert demonstrations into a local LeRobotDataset v3.

Example::

    lerobot-histat-record --env.type=maniskill --env.task=PickCube-v1 \\
        --extra_tasks='[PushCube-v1]' --num_episodes=100 --seed=0 \\
        --root=outputs/demos/pick_push --repo_id=local/pick_push \\
        --env.obs_type=pixels_agent_pos --env.camera_names='[base_camera]' --use_videos=true

What it writes per frame: ``observation.state`` (env ``agent_pos``), ``observation.environment_state``,
``observation.images.<cam>`` (and ``<cam>_depth`` when the env gives depth), ``action`` (the expert's
action at that observation) and the task text (``env.task_description``), at the env's fps.

Behaviour worth knowing:

* Only successful episodes are kept; failures are discarded (their seeds are still used up).
* ``--num_episodes`` is the number of successful episodes wanted *per task*. Episodes already in the
  dataset count, so rerunning the same command after an interruption continues where it stopped.
* Durability: after every saved episode the dataset is finalized (parquet footers written) and
  re-opened with ``LeRobotDataset.resume``; a crash or ``kill -9`` loses at most the episode being
  recorded. On the next run, traces of an interrupted episode (unreadable trailing metadata file,
  counters in ``info.json`` that ran ahead) are repaired; the files set aside go to
  ``<root>/.interrupted/`` (nothing is deleted). While recording, each episode therefore lives in its
  own parquet/mp4 files; when a run completes every task, they are packed into LeRobot's usual large
  files with ``aggregate_datasets`` (built in a copy beside the root, swapped in by two renames;
  ``--compact=false`` skips it). ``--checkpoint_every=N`` trades durability for fewer checkpoints.
* Seeds: attempt ``a`` of a task resets the env with ``seed + a`` and seeds the expert's rng with it;
  attempts are counted in ``<root>/meta/histat_recording.json`` (written before each attempt), so a
  resumed run never repeats a seed.
* Several tasks: ``--extra_tasks=[...]`` (same env type and settings) or several runs into the same
  ``--root`` append episodes with new ``task_index`` values. All tasks must produce the same features;
  ``--env_state_pad_to=N`` zero-pads ``environment_state`` so tasks with different object counts fit.
* A root holding something else (another dataset's features/fps/robot, or non-dataset files) is refused
  with an error before anything is written.
"""

# No `from __future__ import annotations`: lerobot's parser.wrap reads the real RecordConfig type
# from record_cli's annotations.
import dataclasses
import hashlib
import json
import logging
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import draccus
import numpy as np
from lerobot.configs import parser
from lerobot.envs.configs import EnvConfig

from lerobot_histat.cli.errors import explain_parsing_error
from lerobot_histat.datasets import features as ft

logger = logging.getLogger(__name__)

SIDECAR = "meta/histat_recording.json"
INTERRUPTED_DIR = ".interrupted"


@dataclass
class RecordConfig:
    """Options of ``lerobot-histat-record`` (LeRobot/draccus style: ``--env.type=...``)."""

    env: EnvConfig
    #: dataset id written into the metadata; nothing is pushed to the Hub
    repo_id: str = "local/histat_demos"
    #: dataset folder; default ``$HF_LEROBOT_HOME/<repo_id>``
    root: str | None = None
    #: successful episodes wanted per task (episodes already in ``root`` count)
    num_episodes: int = 50
    #: base seed: attempt ``a`` of a task uses ``seed + a``
    seed: int = 0
    #: more tasks of the same env type recorded into the same dataset after ``env.task``
    extra_tasks: list[str] = field(default_factory=list)
    #: camera frames as mp4 videos (LeRobot's default) or as PNG images inside the parquet files
    use_videos: bool = True
    #: give up on a task after this many attempts; 0 = ``3 * num_episodes + 10``
    max_attempts: int = 0
    #: finalize + reopen the dataset every N saved episodes (1 = every episode is durable)
    checkpoint_every: int = 1
    #: zero-pad ``environment_state`` to this length (0 = no padding), for tasks of different sizes
    env_state_pad_to: int = 0
    #: video codec for camera streams (LeRobot's default is libsvtav1)
    vcodec: str = "libsvtav1"
    #: when every task has its episodes, merge the one-file-per-episode checkpoints into LeRobot's usual
    #: large files (reading a dataset of many small files is slow); done in a copy, swapped in atomically
    compact: bool = True

    def __post_init__(self) -> None:
        if self.num_episodes < 0:
            raise ValueError(f"--num_episodes must be >= 0, got {self.num_episodes}")
        if self.checkpoint_every < 1:
            raise ValueError(f"--checkpoint_every must be >= 1, got {self.checkpoint_every}")
        if self.max_attempts < 0:
            raise ValueError(f"--max_attempts must be >= 0 (0 = automatic), got {self.max_attempts}")
        if isinstance(self.extra_tasks, str):
            self.extra_tasks = [t.strip() for t in self.extra_tasks.strip("[]").split(",") if t.strip()]

    @property
    def tasks(self) -> list[str]:
        tasks = [self.env.task, *self.extra_tasks]
        if len(set(tasks)) != len(tasks):
            raise ValueError(f"tasks are listed twice: {tasks}; give each task once")
        return tasks

    @property
    def attempt_budget(self) -> int:
        return self.max_attempts or 3 * self.num_episodes + 10

    @property
    def root_path(self) -> Path:
        if self.root:
            return Path(self.root).expanduser()
        from lerobot.utils.constants import HF_LEROBOT_HOME

        return Path(HF_LEROBOT_HOME) / self.repo_id


@dataclass
class TaskReport:
    task: str
    description: str
    existing: int = 0
    recorded: int = 0
    attempts: int = 0
    failures: int = 0
    frames: int = 0
    seconds: float = 0.0

    @property
    def total(self) -> int:
        return self.existing + self.recorded


class DatasetMismatchError(ValueError):
    """The root already holds a dataset that the new recording does not fit."""


# -- the root folder --------------------------------------------------------------------------------------
def inspect_root(root: Path) -> str:
    """``"absent"``, ``"empty"`` or ``"dataset"``; anything else in the folder is refused."""
    if not root.exists():
        return "absent"
    if not root.is_dir():
        raise ValueError(f"--root {root} exists and is not a folder; choose a new folder for the dataset")
    if (root / "meta" / "info.json").is_file():
        return "dataset"
    if any(root.iterdir()):
        raise ValueError(
            f"--root {root} is not empty and holds no LeRobotDataset (no meta/info.json); refusing to write "
            "into it. Choose a new or empty folder, or the root of an existing dataset to append to."
        )
    return "empty"


def _set_aside(root: Path, path: Path, stamp: str) -> Path:
    dest = root / INTERRUPTED_DIR / stamp / path.relative_to(root)
    dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.move(str(path), str(dest))
    return dest


def _parquet_readable(path: Path) -> bool:
    import pyarrow.parquet as pq

    try:
        pq.read_metadata(path)
        return True
    except Exception:  # noqa: BLE001  (a footerless file raises ArrowInvalid / OSError)
        return False


def _unflatten_episode_stats(row: dict[str, Any]) -> dict[str, dict[str, np.ndarray]]:
    stats: dict[str, dict[str, np.ndarray]] = {}
    for key, value in row.items():
        if not key.startswith("stats/") or value is None:
            continue
        _, feat, stat = key.split("/", 2)
        stats.setdefault(feat, {})[stat] = np.asarray(value.tolist() if hasattr(value, "tolist") else value)
    return stats


def recover_interrupted(root: Path) -> list[str]:
    """Repair what an interrupted recording leaves behind; returns what was done (empty if nothing).

    A saved-and-finalized episode is one whose row is in a readable ``meta/episodes`` parquet file
    (LeRobot closes the data file before it writes that row). Anything past the last such episode was
    never complete: unreadable trailing metadata files are set aside under ``.interrupted/``, and
    ``info.json`` / ``stats.json`` are rolled back to the complete episodes (old copies set aside too).
    """
    import pandas as pd
    from lerobot.datasets.compute_stats import aggregate_stats
    from lerobot.datasets.io_utils import load_info, write_info, write_stats

    actions: list[str] = []
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for tmp in sorted(root.glob("tmp*")):  # video encoder temp dirs of an episode in flight
        if tmp.is_dir():
            actions.append(f"set aside temp folder {tmp.name} -> {_set_aside(root, tmp, stamp)}")
    if (root / "images").is_dir():  # staging frames of an episode in flight
        actions.append(f"set aside staging images -> {_set_aside(root, root / 'images', stamp)}")

    ep_files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    for path in ep_files:
        if not _parquet_readable(path):
            actions.append(f"set aside unreadable episode metadata {path.relative_to(root)}")
            _set_aside(root, path, stamp)
    ep_files = [p for p in ep_files if p.exists()]
    frames = [pd.read_parquet(p) for p in ep_files]
    episodes = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()
    if len(episodes):
        episodes = episodes.sort_values("episode_index").reset_index(drop=True)
        expected = list(range(len(episodes)))
        if episodes["episode_index"].tolist() != expected:
            raise RuntimeError(
                f"{root}: episode metadata has gaps or duplicates ({episodes['episode_index'].tolist()[:20]}...); "
                "this is not the trace of an interrupted recording. Inspect the dataset "
                "(lerobot-edit-dataset can delete broken episodes) before recording into it."
            )
        for _, row in episodes.iterrows():
            data = root / f"data/chunk-{int(row['data/chunk_index']):03d}/file-{int(row['data/file_index']):03d}.parquet"
            if not _parquet_readable(data):
                raise RuntimeError(
                    f"{root}: episode {int(row['episode_index'])} points to the unreadable data file {data}. "
                    "Delete that episode with `lerobot-edit-dataset --operation.type=delete_episodes` "
                    "(or record into a new root)."
                )

    info = load_info(root)
    n_eps = len(episodes)
    n_frames = int(episodes["dataset_to_index"].iloc[-1]) if n_eps else 0
    if info.total_episodes != n_eps or info.total_frames != n_frames:
        backup = root / INTERRUPTED_DIR / stamp
        backup.mkdir(parents=True, exist_ok=True)
        for name in ("info.json", "stats.json"):
            if (root / "meta" / name).exists():
                shutil.copy2(root / "meta" / name, backup / f"{name}.before_repair")
        actions.append(
            f"rolled info.json back from {info.total_episodes} episodes / {info.total_frames} frames to the "
            f"{n_eps} complete episodes / {n_frames} frames"
        )
        info.total_episodes = n_eps
        info.total_frames = n_frames
        info.splits = {"train": f"0:{n_eps}"}
        write_info(info, root)
        if n_eps:
            write_stats(aggregate_stats([_unflatten_episode_stats(r) for r in episodes.to_dict("records")]), root)
        elif (root / "meta" / "stats.json").exists():
            (root / "meta" / "stats.json").unlink()  # a copy was set aside above
    for a in actions:
        logger.warning("recovering %s: %s", root, a)
    return actions


# -- compaction ------------------------------------------------------------------------------------------
def _compaction_paths(root: Path) -> tuple[Path, Path]:
    return root.parent / f".{root.name}.compacting", root.parent / f".{root.name}.precompact"


def recover_compaction(root: Path) -> None:
    """Finish or undo a compaction that was interrupted (see :func:`compact_dataset`)."""
    tmp, old = _compaction_paths(root)
    if old.exists():
        if not root.exists() or not (root / "meta" / "info.json").exists():
            if root.exists():
                root.rmdir()  # empty: the swap stopped between its two renames
            os.replace(old, root)  # killed between the two renames: the original comes back
            logger.warning("restored %s from an interrupted compaction", root)
        else:
            shutil.rmtree(old)  # killed after the swap: the old copy is no longer needed
    if tmp.exists():
        shutil.rmtree(tmp)  # an unfinished copy; the original was never touched


def data_file_count(root: Path) -> int:
    return len(list((root / "data").glob("*/*.parquet")))


def _fix_episode_file_indices(root: Path) -> None:
    """Make ``meta/episodes/{chunk,file}_index`` name the file each row is in.

    lerobot 0.6.1's ``aggregate_datasets`` copies these two columns from the source unchanged, so after
    packing they point at files that do not exist; a later aggregate (or our next compaction) then fails.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    for path in sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
        chunk = int(path.parent.name.removeprefix("chunk-"))
        file = int(path.stem.removeprefix("file-"))
        table = pq.read_table(path)
        for name, value in (("meta/episodes/chunk_index", chunk), ("meta/episodes/file_index", file)):
            i = table.schema.get_field_index(name)
            if i >= 0:
                column = pa.array([value] * table.num_rows, type=table.schema.field(name).type)
                table = table.set_column(i, name, column)
        pq.write_table(table, path)


def compact_dataset(root: Path, repo_id: str) -> bool:
    """Rewrite the dataset at ``root`` with LeRobot's ``aggregate_datasets`` into few large files.

    The copy is built beside ``root``, checked (episode/frame/task counts), then swapped in with two
    renames; an interruption at any point leaves either the original or the compacted dataset, which
    :func:`recover_compaction` sorts out on the next run. Returns False when there was nothing to do.
    """
    from lerobot.datasets.aggregate import aggregate_datasets
    from lerobot.datasets.io_utils import load_info

    if data_file_count(root) <= 1:
        return False
    recover_compaction(root)
    tmp, old = _compaction_paths(root)
    logger.info("compacting %s (%d data files)", root, data_file_count(root))
    aggregate_datasets([repo_id], repo_id, roots=[root], aggr_root=tmp)
    _fix_episode_file_indices(tmp)
    a, b = load_info(root), load_info(tmp)
    if (a.total_episodes, a.total_frames, a.total_tasks) != (b.total_episodes, b.total_frames, b.total_tasks):
        shutil.rmtree(tmp)
        raise RuntimeError(
            f"compaction of {root} changed the counts ({a.total_episodes}/{a.total_frames}/{a.total_tasks} -> "
            f"{b.total_episodes}/{b.total_frames}/{b.total_tasks}); the original is kept unchanged"
        )
    for extra in (SIDECAR, INTERRUPTED_DIR):  # our own files travel with the dataset
        if (root / extra).exists():
            dest = tmp / extra
            dest.parent.mkdir(parents=True, exist_ok=True)
            (shutil.copytree if (root / extra).is_dir() else shutil.copy2)(root / extra, dest)
    os.replace(root, old)
    os.replace(tmp, root)
    shutil.rmtree(old)
    # LeRobot keeps a process-wide video decoder cache keyed by path; the paths now hold other videos.
    from lerobot.datasets import video_utils

    cache = getattr(video_utils, "_default_decoder_cache", None)
    if cache is not None and hasattr(cache, "clear"):
        cache.clear()
    return True


# -- the sidecar with attempt counters ---------------------------------------------------------------------
def load_sidecar(root: Path) -> dict:
    path = root / SIDECAR
    if not path.exists():
        return {"version": 1, "tasks": {}}
    with open(path) as f:
        return json.load(f)


def save_sidecar(root: Path, data: dict) -> None:
    """Atomic write (tmp + rename) so a crash never leaves a half-written counter file."""
    path = root / SIDECAR
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def next_seed(state: dict, base_seed: int) -> int:
    """Next unused seed ``base_seed + attempt`` for a task's sidecar ``state`` (mutated)."""
    tried = set(state.setdefault("seeds_tried", []))
    attempt = state.setdefault("attempts", 0)
    seed = base_seed + attempt
    while seed in tried:
        attempt += 1
        seed = base_seed + attempt
    state["attempts"] = attempt + 1
    state["seeds_tried"].append(seed)
    return seed


# -- env side ----------------------------------------------------------------------------------------------
def task_env_config(env_cfg: EnvConfig, task: str) -> EnvConfig:
    """A copy of ``env_cfg`` for another task; the env config's own validation runs on it.

    Fields that the config derived from its task in ``__post_init__`` (e.g. ``episode_length=0`` ->
    the task's default, ``features``) are reset to their defaults so the new task derives its own.
    """
    cls = type(env_cfg)
    init_fields = [f for f in dataclasses.fields(env_cfg) if f.init]
    given = {f.name: getattr(env_cfg, f.name) for f in init_fields}
    given.pop("features", None)
    given.pop("features_map", None)

    def default(f: dataclasses.Field):
        if f.default is not dataclasses.MISSING:
            return f.default
        if f.default_factory is not dataclasses.MISSING:
            return f.default_factory()
        return dataclasses.MISSING

    for f in init_fields:
        if f.name in ("task", "features", "features_map") or default(f) is dataclasses.MISSING:
            continue
        if given[f.name] == default(f):
            continue
        try:  # does the config derive this value by itself from the default?
            probe = cls(**{**given, f.name: default(f)})
        except Exception:  # noqa: BLE001
            continue
        if getattr(probe, f.name) == given[f.name]:
            given[f.name] = default(f)
    given["task"] = task
    return cls(**given)


def robot_type_of(env_cfg: EnvConfig) -> str:
    for attr in ("robot", "robot_uids", "robot_type"):
        value = getattr(env_cfg, attr, None)
        if isinstance(value, str) and value:
            return value
    return env_cfg.type


def episode_limit(env_cfg: EnvConfig, env) -> int:
    limit = getattr(env_cfg, "episode_length", 0) or getattr(env, "_max_episode_steps", 0)
    if not limit and getattr(env, "spec", None) is not None:
        limit = env.spec.max_episode_steps or 0
    return int(limit or 500)


def _pad(obs: dict, pad_to: int) -> dict:
    if not pad_to or "environment_state" not in obs:
        return obs
    es = np.asarray(obs["environment_state"], dtype=np.float32)
    if es.shape[0] > pad_to:
        raise ValueError(
            f"environment_state has {es.shape[0]} values, more than --env_state_pad_to={pad_to}; "
            f"raise --env_state_pad_to to at least {es.shape[0]}"
        )
    return {**obs, "environment_state": np.pad(es, (0, pad_to - es.shape[0]))}


class TaskRecorder:
    """One task's env + expert, producing frames of successful episodes."""

    def __init__(self, cfg: RecordConfig, env_cfg: EnvConfig, expert_factory: Callable | None = None):
        self.cfg = cfg
        self.env_cfg = env_cfg
        self.env = env_cfg.make_single_env(render_mode=None)
        factory = expert_factory or _default_expert_factory
        self.expert = factory(env_cfg.type, env_cfg.task)
        self.description: str = getattr(self.env, "task_description", None) or str(env_cfg.task)
        self.limit = episode_limit(env_cfg, self.env)
        obs, _ = self.env.reset(seed=cfg.seed)
        self.features = ft.features_from_observation(
            _pad(obs, cfg.env_state_pad_to),
            action_dim=int(np.prod(self.env.action_space.shape)),
            use_videos=cfg.use_videos,
            state_names=getattr(self.env, "agent_pos_names", None),
            env_state_names=None if cfg.env_state_pad_to else getattr(self.env, "environment_state_names", None),
            action_names=getattr(self.env, "action_names", None),
        )
        self.fps = int(env_cfg.fps)
        self.robot_type = robot_type_of(env_cfg)

    def rollout(self, seed: int, add_frame: Callable[[dict], None]) -> tuple[bool, int]:
        """Run one expert episode from ``env.reset(seed)``; frames go to ``add_frame``. (success, length)."""
        obs, info = self.env.reset(seed=seed)
        self.expert.reset(self.env, np.random.default_rng(seed))
        success = False
        for t in range(self.limit):
            action = np.asarray(self.expert.act(self.env), dtype=np.float32).reshape(self.env.action_space.shape)
            frame = ft.observation_to_frame(_pad(obs, self.cfg.env_state_pad_to), self.features)
            frame["action"] = action.reshape(-1)
            frame["task"] = self.description
            add_frame(frame)
            obs, _reward, terminated, truncated, info = self.env.step(action)
            success = bool(info.get("is_success", False))
            if success or terminated or truncated:
                return success, t + 1
        return success, self.limit

    def close(self) -> None:
        self.env.close()


def _default_expert_factory(env_type: str, task: str):
    from lerobot_histat.experts.base import make_expert

    return make_expert(env_type, task)


# -- the dataset side ---------------------------------------------------------------------------------------
def check_compatible(root: Path, features: dict, fps: int, robot_type: str) -> None:
    """Raise :class:`DatasetMismatchError` when the dataset at ``root`` is not what we would write."""
    from lerobot.datasets.io_utils import load_info

    info = load_info(root)
    diffs = ft.feature_differences(info.features, features, ("the existing dataset", "the new recording"))
    problems = [f"features: {d}" for d in diffs]
    if int(info.fps) != int(fps):
        problems.append(f"fps: existing {info.fps}, new {fps}")
    if (info.robot_type or None) != (robot_type or None):
        problems.append(f"robot_type: existing {info.robot_type!r}, new {robot_type!r}")
    if problems:
        raise DatasetMismatchError(
            f"--root {root} already holds a different dataset; nothing was written. Differences:\n  - "
            + "\n  - ".join(problems)
            + "\nRecord into a new --root, or match the existing dataset's env settings."
        )


def episodes_per_task(root: Path) -> dict[str, int]:
    """Number of saved episodes per task text in the dataset at ``root``."""
    import pandas as pd

    counts: dict[str, int] = {}
    for path in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        for tasks in pd.read_parquet(path, columns=["tasks"])["tasks"]:
            for task in list(tasks):
                counts[task] = counts.get(task, 0) + 1
    return counts


_EPISODE_TABLES: dict[str, tuple[tuple[int, int], Any]] = {}


def fast_load_episodes(local_dir: Path):
    """Drop-in for ``lerobot.datasets.io_utils.load_episodes``: the same rows and columns (no
    ``stats/*``), as an in-memory ``datasets.Dataset``; unchanged files are read once per process."""
    import datasets
    import pyarrow as pa
    import pyarrow.parquet as pq
    from datasets.table import InMemoryTable

    paths = sorted((Path(local_dir) / "meta" / "episodes").glob("*/*.parquet"))
    if not paths:
        raise FileNotFoundError(f"no episode metadata under {local_dir}/meta/episodes")
    tables = []
    digest = hashlib.sha256()
    for path in paths:
        st = path.stat()
        key = (st.st_size, st.st_mtime_ns)
        digest.update(f"{path}:{key}".encode())
        hit = _EPISODE_TABLES.get(str(path))
        if hit is None or hit[0] != key:
            table = pq.read_table(path)
            table = table.select([c for c in table.column_names if not c.startswith("stats/")])
            hit = _EPISODE_TABLES[str(path)] = (key, table)
        tables.append(hit[1])
    table = pa.concat_tables(tables, promote_options="default").combine_chunks()
    # An explicit fingerprint: without one `datasets` pickles the whole table to hash it (seconds).
    return datasets.Dataset(InMemoryTable(table), fingerprint=digest.hexdigest()[:32])


class DatasetHandle:
    """Opens/creates the LeRobotDataset and checkpoints it (finalize + resume) for durability."""

    def __init__(self, cfg: RecordConfig, features: dict, fps: int, robot_type: str):
        from lerobot.configs import RGBEncoderConfig
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        self._cls = LeRobotDataset
        self.cfg = cfg
        self.root = cfg.root_path
        self._encoder = RGBEncoderConfig(vcodec=cfg.vcodec)
        state = inspect_root(self.root)
        if state == "dataset":
            self.ds = self._resume()
        else:
            if state == "empty":
                self.root.rmdir()  # LeRobot creates the folder itself and refuses an existing one
            self.ds = LeRobotDataset.create(
                cfg.repo_id, fps=fps, features=features, root=self.root, robot_type=robot_type,
                use_videos=cfg.use_videos, rgb_encoder=self._encoder,
            )
        self._since_checkpoint = 0

    def _resume(self):
        # LeRobot's resume reloads all episode metadata through `datasets.Dataset.from_parquet`, which
        # builds an on-disk cache each time: seconds per call with a few hundred one-episode files,
        # i.e. quadratic over a recording. The same rows read with pyarrow (files cached by size and
        # mtime) give the same Dataset in milliseconds.
        from unittest import mock

        from lerobot.datasets import dataset_metadata

        with mock.patch.object(dataset_metadata, "load_episodes", fast_load_episodes):
            return self._cls.resume(self.cfg.repo_id, root=self.root, rgb_encoder=self._encoder)

    def save_episode(self) -> None:
        import datasets

        # LeRobot's metadata loading re-enables datasets' bars; one "Map" bar per episode is noise.
        datasets.disable_progress_bars()
        self.ds.save_episode()
        self._since_checkpoint += 1
        if self._since_checkpoint >= self.cfg.checkpoint_every:
            self.checkpoint()

    def checkpoint(self) -> None:
        if self._since_checkpoint == 0:
            return
        self.ds.finalize()
        self.ds = self._resume()
        self._since_checkpoint = 0

    def close(self) -> None:
        if self.ds.has_pending_frames():
            self.ds.clear_episode_buffer()
        self.ds.finalize()


def record_dataset(cfg: RecordConfig, expert_factory: Callable | None = None) -> list[TaskReport]:
    """Record ``cfg.num_episodes`` successful expert episodes for each task into ``cfg.root``."""
    from tqdm.auto import tqdm

    root = cfg.root_path
    recover_compaction(root)
    tasks = cfg.tasks
    env_cfgs = [cfg.env if t == cfg.env.task else task_env_config(cfg.env, t) for t in tasks]
    state = inspect_root(root)  # refuses non-dataset folders before any env is built

    recorders: list[TaskRecorder] = []
    try:
        for env_cfg in env_cfgs:
            recorders.append(TaskRecorder(cfg, env_cfg, expert_factory))
        first = recorders[0]
        for rec in recorders[1:]:
            diffs = ft.feature_differences(first.features, rec.features, (first.env_cfg.task, rec.env_cfg.task))
            if diffs or rec.fps != first.fps:
                raise DatasetMismatchError(
                    f"tasks {first.env_cfg.task!r} and {rec.env_cfg.task!r} give different dataset features "
                    f"and cannot share one dataset: {diffs or [f'fps {first.fps} vs {rec.fps}']}. "
                    "Use --env_state_pad_to=N if only environment_state sizes differ, or separate roots."
                )
        if state == "dataset":
            check_compatible(root, first.features, first.fps, first.robot_type)
            recover_interrupted(root)  # only once we know the dataset is ours to append to
        handle = DatasetHandle(cfg, first.features, first.fps, first.robot_type)
        reports = []
        try:
            existing = episodes_per_task(root)
            sidecar = load_sidecar(root)
            for rec in recorders:
                reports.append(_record_task(cfg, rec, handle, sidecar, existing.get(rec.description, 0), tqdm))
        finally:
            handle.close()
    finally:
        for rec in recorders:
            rec.close()
    if cfg.compact and all(r.total >= cfg.num_episodes for r in reports):
        compact_dataset(root, cfg.repo_id)
    return reports


def _record_task(cfg: RecordConfig, rec: TaskRecorder, handle: DatasetHandle, sidecar: dict, existing: int, tqdm):
    root = handle.root
    task_state = sidecar["tasks"].setdefault(str(rec.env_cfg.task), {"attempts": 0, "seeds_tried": []})
    report = TaskReport(task=str(rec.env_cfg.task), description=rec.description, existing=existing)
    t0 = time.perf_counter()
    bar = tqdm(total=cfg.num_episodes, initial=min(existing, cfg.num_episodes), desc=f"{report.task} episodes",
               unit="ep", dynamic_ncols=True)
    try:
        while report.total < cfg.num_episodes:
            if report.attempts >= cfg.attempt_budget:
                logger.error(
                    "%s: gave up after %d attempts in this run (%d successes); raise --max_attempts or check the expert",
                    report.task, report.attempts, report.recorded,
                )
                break
            seed = next_seed(task_state, cfg.seed)
            save_sidecar(root, sidecar)  # the seed counts as used before the attempt runs
            report.attempts += 1
            success, length = rec.rollout(seed, handle.ds.add_frame)
            if success:
                handle.save_episode()
                task_state.setdefault("successful_seeds", []).append(seed)
                report.recorded += 1
                report.frames += length
                bar.update(1)
            else:
                handle.ds.clear_episode_buffer()
                task_state.setdefault("failed_seeds", []).append(seed)
                report.failures += 1
            save_sidecar(root, sidecar)
            bar.set_postfix(attempts=report.attempts, successes=report.recorded, failures=report.failures)
    finally:
        bar.close()
        report.seconds = time.perf_counter() - t0
    return report


def _import_env_types() -> None:
    """Register our env types with draccus before the CLI is parsed."""
    try:
        import lerobot_histat.envs  # noqa: F401
    except ImportError as e:  # an env type whose module is missing: the others still work
        logger.warning("could not import lerobot_histat.envs (%s); only already-registered env types work", e)


@parser.wrap()
def record_cli(cfg: RecordConfig) -> list[TaskReport]:
    reports = record_dataset(cfg)
    total = sum(r.total for r in reports)
    print(f"\nDataset {cfg.repo_id} at {cfg.root_path}:")
    print(f"{'task':<22} {'existing':>8} {'new':>5} {'attempts':>8} {'success rate':>12} {'frames/s':>9}")
    for r in reports:
        rate = f"{r.recorded / r.attempts:.0%}" if r.attempts else "-"
        fps = f"{r.frames / r.seconds:.1f}" if r.seconds > 0 and r.frames else "-"
        print(f"{r.task:<22} {r.existing:>8} {r.recorded:>5} {r.attempts:>8} {rate:>12} {fps:>9}")
    print(f"total episodes for these tasks: {total}")
    short = [r.task for r in reports if r.total < cfg.num_episodes]
    if short:
        raise SystemExit(f"fewer than {cfg.num_episodes} successful episodes for: {', '.join(short)}")
    return reports


def main() -> None:
    import datasets

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    datasets.disable_progress_bars()  # one "Map" bar per saved episode would drown our own bar
    _import_env_types()
    try:
        record_cli()
    except draccus.utils.ParsingError as e:
        raise SystemExit(explain_parsing_error(e)) from None
    except (DatasetMismatchError, ValueError) as e:  # bad input: the message names problem and fix
        logger.debug("bad input", exc_info=True)
        raise SystemExit(f"error: {e}") from None


if __name__ == "__main__":
    main()
