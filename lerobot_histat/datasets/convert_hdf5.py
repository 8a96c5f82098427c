"""``lerobot-histat-convert``: robomimic-style HDF5 demonstrations -> a local LeRobotDataset v3.

This is the file format of robosuite demonstrations after robomimic's ``dataset_states_to_obs``, and of
RoboCasa and MimicGen datasets::

    data/                      attrs: env_args = JSON {"env_name", "env_kwargs": {"robots", "control_freq", ...}}
      demo_0/                  attrs: num_samples, (RoboCasa) ep_meta = JSON {"lang": "...", ...}
        actions                (T, A)
        obs/<key>              (T, ...) e.g. robot0_eef_pos, robot0_eef_quat, robot0_gripper_qpos, object,
                               <cam>_image (T, H, W, 3) uint8, <cam>_depth (T, H, W, 1)
        states, rewards, dones (not needed; ignored)

Example::

    lerobot-histat-convert --inputs='[lift_ur5e.hdf5,stack_ur5e.hdf5]' --root=outputs/ur5e_demos \\
        --repo_id=local/ur5e_demos --cameras='[agentview,robot0_eye_in_hand]'

Mapping (configurable): ``observation.state`` = concatenation of ``--state_keys`` (default eef position,
eef quaternion, gripper qpos); ``observation.environment_state`` = concatenation of ``--env_state_keys``
(default robosuite's ``object`` vector; ``[]`` for none); ``observation.images.<cam>`` from
``obs/<cam>_image`` (``--cameras``; default: every ``*_image`` key of the file) and, with
``--use_depth``, ``observation.images.<cam>_depth`` from ``obs/<cam>_depth`` stored as 3-channel uint8
like the recorder does (float depth in [0, 1], robosuite's normalised depth, is scaled by 255).
``action`` = ``actions``. The robot (``robot_type``) comes from ``env_args.env_kwargs.robots``; fps from
``env_kwargs.control_freq`` unless ``--fps`` is given.

Task text per episode: the demo's ``ep_meta["lang"]`` (RoboCasa) if present, else ``--tasks`` (one per
input file) or ``--task``, else the known description of ``env_args.env_name`` (our robosuite env type's
table), else the env name itself. Several files -> several tasks in one dataset (one ``task_index``
each). ``meta/histat_conversion.json`` records the source file and demo of every episode.

To get exactly the observations of our ``--env.type=robosuite`` env (e.g. to evaluate a policy trained
on converted demos there), use ``--state_keys='[robot0_eef_pos,robot0_eef_quat,robot0_gripper_qpos,
robot0_joint_pos]'`` (the env's ``agent_pos`` order; ``object`` is its ``environment_state``) and
``--flip_images=true`` when the file holds robosuite's default OpenGL-convention (upside-down) frames,
which the env flips upright.

Every file is checked completely (keys, lengths, shapes, robots) before anything is written; the output
root must be new or empty.
"""

# No `from __future__ import annotations`: lerobot's parser.wrap reads ConvertConfig from annotations.
import json
import logging
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import draccus
import numpy as np
from lerobot.configs import parser
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

from lerobot_histat.cli.errors import explain_parsing_error
from lerobot_histat.datasets.features import to_rgb_uint8

logger = logging.getLogger(__name__)

DEFAULT_STATE_KEYS = ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]
DEFAULT_ENV_STATE_KEYS = ["object"]
SIDECAR = "meta/histat_conversion.json"
EXPECTED_LAYOUT = (
    "expected robomimic layout: /data (attr env_args JSON) / demo_<i> (attr num_samples) with datasets "
    "'actions' (T, A) and 'obs/<key>' (T, ...)"
)


@dataclass
class ConvertConfig:
    """Options of ``lerobot-histat-convert``."""

    #: robomimic-style HDF5 files; each becomes one task (or the demos' own ep_meta languages)
    inputs: list[str] = field(default_factory=list)
    repo_id: str = "local/converted"
    #: output folder (must not exist, or be empty); default ``$HF_LEROBOT_HOME/<repo_id>``
    root: str | None = None
    #: obs keys concatenated into observation.state
    state_keys: list[str] = field(default_factory=lambda: list(DEFAULT_STATE_KEYS))
    #: obs keys concatenated into observation.environment_state ([] = no such feature)
    env_state_keys: list[str] = field(default_factory=lambda: list(DEFAULT_ENV_STATE_KEYS))
    #: cameras (obs/<cam>_image); None = all found in the first file, [] = none
    cameras: list[str] | None = None
    #: also store obs/<cam>_depth as observation.images.<cam>_depth
    use_depth: bool = False
    #: flip images upside down (robosuite renders with OpenGL's bottom-left origin)
    flip_images: bool = False
    #: task text for all files (overridden per demo by ep_meta["lang"])
    task: str | None = None
    #: task text per input file, same order as --inputs
    tasks: list[str] = field(default_factory=list)
    #: 0 = env_kwargs.control_freq of the file (else 20)
    fps: int = 0
    #: override the robot name read from env_args
    robot_type: str | None = None
    use_videos: bool = True
    #: convert at most this many demos per file (0 = all)
    max_episodes_per_file: int = 0
    vcodec: str = "libsvtav1"

    def __post_init__(self) -> None:
        for name in ("inputs", "state_keys", "env_state_keys", "tasks", "cameras"):
            value = getattr(self, name)
            if isinstance(value, str):  # --inputs=a.hdf5,b.hdf5
                setattr(self, name, [v.strip() for v in value.strip("[]").split(",") if v.strip()])
        if not self.inputs:
            raise ValueError("--inputs is empty; give one or more HDF5 files, e.g. --inputs='[demo.hdf5]'")
        if self.tasks and len(self.tasks) != len(self.inputs):
            raise ValueError(f"--tasks has {len(self.tasks)} entries for {len(self.inputs)} --inputs; give one per file")
        if not self.state_keys:
            raise ValueError("--state_keys is empty; observation.state needs at least one obs key")
        if self.fps < 0 or self.max_episodes_per_file < 0:
            raise ValueError("--fps and --max_episodes_per_file must be >= 0")

    @property
    def root_path(self) -> Path:
        if self.root:
            return Path(self.root).expanduser()
        from lerobot.utils.constants import HF_LEROBOT_HOME

        return Path(HF_LEROBOT_HOME) / self.repo_id


class HDF5FormatError(ValueError):
    """An input file does not follow the robomimic layout the converter reads."""


@dataclass
class FilePlan:
    """What one input file contributes, checked before anything is written."""

    path: Path
    demos: list[str]
    robot: str | None
    fps: int | None
    env_name: str | None
    default_task: str
    dims: dict[str, tuple]  # feature key -> per-frame shape


def _demo_sort_key(name: str) -> tuple:
    m = re.search(r"(\d+)$", name)
    return (0, int(m.group(1)), name) if m else (1, 0, name)


def _json_attr(obj, name: str, where: str) -> dict | None:
    if name not in obj.attrs:
        return None
    raw = obj.attrs[name]
    if isinstance(raw, bytes):
        raw = raw.decode()
    try:
        return json.loads(raw)
    except (TypeError, json.JSONDecodeError) as e:
        raise HDF5FormatError(f"{where}: attribute {name!r} is not valid JSON ({e})") from None


def _robot_of(env_args: dict | None) -> str | None:
    robots = ((env_args or {}).get("env_kwargs") or {}).get("robots")
    if isinstance(robots, (list, tuple)):
        if len(robots) != 1:
            raise HDF5FormatError(f"env_args names {len(robots)} robots {robots}; only single-arm datasets are supported")
        robots = robots[0]
    return str(robots) if robots else None


def _describe(env_name: str | None) -> str | None:
    if not env_name:
        return None
    from lerobot_histat.envs.robosuite import TASK_DESCRIPTIONS  # plain dict; robosuite is not imported

    return TASK_DESCRIPTIONS.get(env_name, env_name)


def _cameras_in(obs_group) -> list[str]:
    return sorted(k.removesuffix("_image") for k in obs_group if k.endswith("_image"))


def inspect_file(cfg: ConvertConfig, path: Path, index: int, cameras: list[str]) -> FilePlan:
    """Check one file completely against what ``cfg`` asks for; raise HDF5FormatError naming the gap."""
    import h5py

    if not path.is_file():
        raise FileNotFoundError(f"input file {path} does not exist")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise HDF5FormatError(f"{path} is not a readable HDF5 file ({e})") from None
    with f:
        if "data" not in f:
            raise HDF5FormatError(f"{path}: missing group '/data'; {EXPECTED_LAYOUT}")
        data = f["data"]
        env_args = _json_attr(data, "env_args", f"{path}:/data")
        demos = sorted((k for k in data if isinstance(data[k], h5py.Group)), key=_demo_sort_key)
        if not demos:
            raise HDF5FormatError(f"{path}: '/data' holds no demo groups; {EXPECTED_LAYOUT}")
        if cfg.max_episodes_per_file:
            demos = demos[: cfg.max_episodes_per_file]
        dims: dict[str, tuple] = {}
        for demo in demos:
            g = data[demo]
            where = f"{path}:/data/{demo}"
            if "actions" not in g:
                raise HDF5FormatError(f"{where}: missing dataset 'actions'; {EXPECTED_LAYOUT}")
            if "obs" not in g:
                raise HDF5FormatError(
                    f"{where}: missing group 'obs'. Raw robosuite recordings hold only MuJoCo states; "
                    "extract observations first (robomimic's dataset_states_to_obs.py)"
                )
            obs = g["obs"]
            n = int(g["actions"].shape[0])
            if "num_samples" in g.attrs and int(g.attrs["num_samples"]) != n:
                raise HDF5FormatError(f"{where}: attr num_samples={int(g.attrs['num_samples'])} but actions has {n} rows")
            if n == 0:
                raise HDF5FormatError(f"{where}: empty demo (0 samples)")
            wanted = {ACTION: ["actions"], OBS_STATE: [f"obs/{k}" for k in cfg.state_keys]}
            if cfg.env_state_keys:
                wanted[OBS_ENV_STATE] = [f"obs/{k}" for k in cfg.env_state_keys]
            for cam in cameras:
                wanted[f"{OBS_IMAGES}.{cam}"] = [f"obs/{cam}_image"]
                if cfg.use_depth:
                    wanted[f"{OBS_IMAGES}.{cam}_depth"] = [f"obs/{cam}_depth"]
            for feat, keys in wanted.items():
                shapes = []
                for key in keys:
                    if key not in g:
                        present = ", ".join(sorted(obs)) or "none"
                        raise HDF5FormatError(
                            f"{where}: missing '{key}' (needed for {feat}); obs keys present: {present}. "
                            "Choose keys that exist with --state_keys / --env_state_keys / --cameras."
                        )
                    ds = g[key]
                    if ds.shape[0] != n:
                        raise HDF5FormatError(f"{where}: '{key}' has {ds.shape[0]} rows, actions has {n}")
                    shapes.append(tuple(ds.shape[1:]))
                if feat.startswith(OBS_IMAGES):
                    shape = shapes[0]
                    if len(shape) == 2:
                        shape = (*shape, 1)
                    if len(shape) != 3 or shape[-1] not in (1, 3):
                        raise HDF5FormatError(f"{where}: '{keys[0]}' has frame shape {shapes[0]}; expected HxWx3 or HxWx1")
                    dim = (shape[0], shape[1], 3)
                else:
                    dim = (int(sum(int(np.prod(s)) for s in shapes)),)
                if feat in dims and dims[feat] != dim:
                    raise HDF5FormatError(f"{where}: {feat} has shape {dim}, earlier demos {dims[feat]}")
                dims[feat] = dim
        env_name = (env_args or {}).get("env_name")
        freq = ((env_args or {}).get("env_kwargs") or {}).get("control_freq")
        task = (cfg.tasks[index] if cfg.tasks else None) or cfg.task or _describe(env_name)
        if task is None:
            task = path.stem
        return FilePlan(
            path=path, demos=demos, robot=_robot_of(env_args), fps=int(freq) if freq else None,
            env_name=env_name, default_task=task, dims=dims,
        )


def _image(arr: np.ndarray, name: str, flip: bool) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.dtype != np.uint8:
        if np.issubdtype(arr.dtype, np.floating) and arr.size and 0.0 <= float(arr.min()) and float(arr.max()) <= 1.0:
            arr = np.rint(arr * 255.0).astype(np.uint8)  # robosuite's normalised depth in [0, 1]
        else:
            raise HDF5FormatError(
                f"{name}: dtype {arr.dtype} with range [{arr.min()}, {arr.max()}]; expected uint8, or float in [0, 1]"
            )
    img = to_rgb_uint8(name, arr)
    return np.ascontiguousarray(img[::-1]) if flip else img


def features_for(plans: list[FilePlan], use_videos: bool, cfg: ConvertConfig) -> dict[str, dict]:
    dims = plans[0].dims
    for p in plans[1:]:
        if p.dims != dims:
            diff = {k: (dims.get(k), p.dims.get(k)) for k in set(dims) | set(p.dims) if dims.get(k) != p.dims.get(k)}
            raise HDF5FormatError(
                f"{p.path} does not fit {plans[0].path} in one dataset: shapes (first file, this file) {diff}"
            )
    feats: dict[str, dict] = {}
    for key, dim in dims.items():
        if key.startswith(OBS_IMAGES):
            feats[key] = {"dtype": "video" if use_videos else "image", "shape": dim,
                          "names": ["height", "width", "channels"]}
        else:
            feats[key] = {"dtype": "float32", "shape": dim, "names": None}
    feats[OBS_STATE]["names"] = _names(plans[0].path, cfg.state_keys)
    if OBS_ENV_STATE in feats:
        feats[OBS_ENV_STATE]["names"] = _names(plans[0].path, cfg.env_state_keys)
    feats[ACTION]["names"] = [f"action_{i}" for i in range(dims[ACTION][0])]
    return feats


def _names(path: Path, keys: list[str]) -> list[str]:
    """``robot0_eef_pos_0, robot0_eef_pos_1, ...``: where each state entry came from."""
    import h5py

    with h5py.File(path, "r") as f:
        g = f["data"][sorted(f["data"], key=_demo_sort_key)[0]]["obs"]
        return [f"{k}_{i}" for k in keys for i in range(int(np.prod(g[k].shape[1:])))]


def convert(cfg: ConvertConfig) -> Path:
    """Convert ``cfg.inputs`` into a new LeRobotDataset at ``cfg.root``; returns the root."""
    import h5py
    from lerobot.configs import RGBEncoderConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm.auto import tqdm

    root = cfg.root_path
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise FileExistsError(
            f"--root {root} already exists and is not empty; the converter writes only into a new or empty "
            "folder (nothing was changed). Choose another --root."
        )
    paths = [Path(p).expanduser() for p in cfg.inputs]
    cameras = cfg.cameras if cfg.cameras is not None else _default_cameras(paths[0])
    plans = [inspect_file(cfg, p, i, cameras) for i, p in enumerate(paths)]

    robots = {p.robot for p in plans}
    robot_type = cfg.robot_type
    if robot_type is None:
        if len(robots) > 1:
            raise HDF5FormatError(
                f"the inputs were recorded with different robots {sorted(map(str, robots))}; convert them into "
                "separate datasets (state dimensions differ), or set --robot_type if they really match"
            )
        robot_type = robots.pop()
    fps = cfg.fps or plans[0].fps or 20
    if not cfg.fps and len({p.fps or 20 for p in plans}) > 1:
        raise HDF5FormatError(f"the inputs have different control_freq {[p.fps for p in plans]}; set --fps explicitly")
    features = features_for(plans, cfg.use_videos, cfg)

    was_empty_dir = root.exists()
    if was_empty_dir:
        root.rmdir()  # empty; LeRobot creates the folder itself
    ds = LeRobotDataset.create(cfg.repo_id, fps=fps, features=features, root=root, robot_type=robot_type,
                               use_videos=cfg.use_videos, rgb_encoder=RGBEncoderConfig(vcodec=cfg.vcodec))
    sources: list[dict[str, Any]] = []
    try:
        bar = tqdm(total=sum(len(p.demos) for p in plans), desc="demos", unit="ep")
        for plan in plans:
            with h5py.File(plan.path, "r") as f:
                for demo in plan.demos:
                    _convert_demo(cfg, ds, f["data"][demo], plan, cameras, f"{plan.path}:/data/{demo}")
                    sources.append({"episode_index": len(sources), "file": str(plan.path), "demo": demo})
                    bar.update(1)
        bar.close()
        ds.finalize()
    except BaseException:
        ds.finalize()
        # the folder held nothing before this run: remove the half-written dataset rather than leave it
        shutil.rmtree(root, ignore_errors=True)
        if was_empty_dir:
            root.mkdir()
        raise
    (root / SIDECAR).write_text(json.dumps({"version": 1, "episodes": sources}, indent=1))
    logger.info("wrote %d episodes (%d tasks) to %s", len(sources), len(ds.meta.tasks), root)
    return root


def _default_cameras(path: Path) -> list[str]:
    """Cameras (``obs/<cam>_image``) of the first demo of ``path``; [] if the file cannot say."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            demos = sorted(f["data"], key=_demo_sort_key)
            return _cameras_in(f["data"][demos[0]]["obs"])
    except (OSError, KeyError, IndexError):
        return []  # inspect_file reports what exactly is wrong with the file


def _convert_demo(cfg: ConvertConfig, ds, g, plan: FilePlan, cameras: list[str], where: str) -> None:
    import datasets

    n = int(g["actions"].shape[0])
    task = plan.default_task
    ep_meta = _json_attr(g, "ep_meta", where)
    if ep_meta and ep_meta.get("lang"):
        task = str(ep_meta["lang"])
    actions = np.asarray(g["actions"][()], dtype=np.float32).reshape(n, -1)
    state = np.concatenate([np.asarray(g[f"obs/{k}"][()], np.float32).reshape(n, -1) for k in cfg.state_keys], 1)
    env_state = (
        np.concatenate([np.asarray(g[f"obs/{k}"][()], np.float32).reshape(n, -1) for k in cfg.env_state_keys], 1)
        if cfg.env_state_keys else None
    )
    images = {f"{OBS_IMAGES}.{cam}": g[f"obs/{cam}_image"][()] for cam in cameras}
    if cfg.use_depth:
        images.update({f"{OBS_IMAGES}.{cam}_depth": g[f"obs/{cam}_depth"][()] for cam in cameras})
    for t in range(n):
        frame: dict[str, Any] = {OBS_STATE: state[t], ACTION: actions[t], "task": task}
        if env_state is not None:
            frame[OBS_ENV_STATE] = env_state[t]
        for key, arr in images.items():
            frame[key] = _image(arr[t], f"{where} {key}", cfg.flip_images)
        ds.add_frame(frame)
    datasets.disable_progress_bars()
    ds.save_episode()


@parser.wrap()
def convert_cli(cfg: ConvertConfig) -> Path:
    root = convert(cfg)
    print(f"converted {len(cfg.inputs)} file(s) into {root}")
    return root


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        convert_cli()
    except draccus.utils.ParsingError as e:
        raise SystemExit(explain_parsing_error(e)) from None
    except (HDF5FormatError, FileNotFoundError, FileExistsError) as e:
        raise SystemExit(f"error: {e}") from None


if __name__ == "__main__":
    main()
