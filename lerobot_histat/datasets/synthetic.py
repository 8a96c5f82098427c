"""Tiny synthetic multi-task LeRobotDatasets, written to disk in seconds, for tests and smoke runs.

Each task ``k`` has its own goal point ``g_k`` in action space. An episode starts from a random state and
follows a noisy proportional controller towards the goal: ``a_t = clip(gain * (g_k - s_t[:A]))``,
``s_{t+1}[:A] = s_t[:A] + dt * a_t``. The remaining state dims are a slow sinusoid, so the state is
informative but the *goal* (which action to take) is only identifiable from the task -- exactly what an
in-context policy should read from its prompt demonstration.

Optional extras: an RGB camera (a blob drawn at the state's first two coordinates, on a task-coloured
background), a depth camera (1 channel), and ``observation.environment_state`` (the goal plus noise, like
object poses in state-only simulated tasks).

Example::

    from lerobot_histat.datasets.synthetic import write_synthetic_dataset
    ds = write_synthetic_dataset("/tmp/syn", "local/syn", n_tasks=3, episodes_per_task=3)
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)

__all__ = ["write_synthetic_dataset", "synthetic_features", "task_text"]


def task_text(task_id: int) -> str:
    """The natural-language task string stored for synthetic task ``task_id``."""
    return f"reach goal {task_id}"


def synthetic_features(
    state_dim: int,
    action_dim: int,
    camera: tuple[int, int] | None,
    depth: bool = False,
    env_state_dim: int = 0,
    use_videos: bool = False,
) -> dict[str, dict]:
    """LeRobot feature spec of the synthetic dataset (images channel-last, as LeRobot records them)."""
    features: dict[str, dict] = {
        "observation.state": {
            "dtype": "float32",
            "shape": (state_dim,),
            "names": [f"s{i}" for i in range(state_dim)],
        },
        "action": {"dtype": "float32", "shape": (action_dim,), "names": [f"a{i}" for i in range(action_dim)]},
    }
    if env_state_dim > 0:
        features["observation.environment_state"] = {
            "dtype": "float32",
            "shape": (env_state_dim,),
            "names": [f"e{i}" for i in range(env_state_dim)],
        }
    img_dtype = "video" if use_videos else "image"
    if camera is not None:
        h, w = camera
        features["observation.images.front"] = {
            "dtype": img_dtype,
            "shape": (h, w, 3),
            "names": ["height", "width", "channels"],
        }
        if depth:
            # Depth as its own 1-channel camera, flagged as a LeRobot depth map (float32 metres, stored
            # losslessly, not divided by 255 when read back).
            features["observation.images.depth"] = {
                "dtype": img_dtype,
                "shape": (h, w, 1),
                "names": ["height", "width", "channels"],
                "info": {"is_depth_map": True},
            }
    return features


def _render(pos: np.ndarray, color: np.ndarray, h: int, w: int) -> np.ndarray:
    """A (h, w, 3) uint8 image: task-coloured background and a white blob at ``pos`` in [-1, 1]^2."""
    img = np.empty((h, w, 3), dtype=np.uint8)
    img[:] = color
    cy = int(np.clip((pos[1] + 1) / 2, 0, 1) * (h - 1))
    cx = int(np.clip((pos[0] + 1) / 2, 0, 1) * (w - 1))
    r = max(1, min(h, w) // 8)
    yy, xx = np.ogrid[:h, :w]
    img[(yy - cy) ** 2 + (xx - cx) ** 2 <= r * r] = 255
    return img


def _depth(pos: np.ndarray, h: int, w: int) -> np.ndarray:
    """A (h, w, 1) float32 depth map in metres: a plane at 1 m with a nearer bump at ``pos``."""
    cy = np.clip((pos[1] + 1) / 2, 0, 1) * (h - 1)
    cx = np.clip((pos[0] + 1) / 2, 0, 1) * (w - 1)
    yy, xx = np.mgrid[:h, :w]
    d = 1.0 - 0.5 * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * (max(1, min(h, w) / 8)) ** 2))
    return d[..., None].astype(np.float32)


def write_synthetic_dataset(
    root: str | Path,
    repo_id: str = "local/synthetic",
    n_tasks: int = 3,
    episodes_per_task: int = 3,
    episode_len: int | tuple[int, int] = 30,
    state_dim: int = 8,
    action_dim: int = 7,
    camera: tuple[int, int] | None = (32, 32),
    fps: int = 10,
    seed: int = 0,
    *,
    depth: bool = False,
    env_state_dim: int = 0,
    use_videos: bool = False,
    overwrite: bool = False,
):
    """Write a small multi-task LeRobotDataset (v3) under ``root`` and return it opened for reading.

    Args:
        root: dataset folder; must not exist (or be empty) unless ``overwrite=True``.
        repo_id: LeRobot repo id recorded in the metadata (nothing is uploaded).
        n_tasks, episodes_per_task: episodes are written task-interleaved
            (task 0 ep 0, task 1 ep 0, ..., task 0 ep 1, ...), so task_index != episode_index // n.
        episode_len: frames per episode, or ``(min, max)`` for random lengths (inclusive).
        state_dim, action_dim: sizes of ``observation.state`` (>= 2 when a camera is used) and ``action``.
        camera: ``(height, width)`` of one RGB camera ``observation.images.front``, or ``None``.
        fps: frames per second stored in the metadata.
        seed: everything (goals, starts, noise) is drawn from ``numpy.random.default_rng(seed)``.
        depth: add a 1-channel camera ``observation.images.depth`` (needs ``camera``).
        env_state_dim: add ``observation.environment_state`` of this size (0: none).
        use_videos: store cameras as MP4 (slower to write; needs an ffmpeg/PyAV encoder) instead of PNG.
        overwrite: delete an existing ``root`` first. Without it an existing non-empty folder is an error,
            so existing data is never destroyed by accident.

    Returns:
        ``LeRobotDataset`` opened from ``root`` (read mode).
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if n_tasks < 1 or episodes_per_task < 1:
        raise ValueError(f"need n_tasks >= 1 and episodes_per_task >= 1, got {n_tasks}, {episodes_per_task}")
    if state_dim < 1 or action_dim < 1:
        raise ValueError(f"need state_dim >= 1 and action_dim >= 1, got {state_dim}, {action_dim}")
    if depth and camera is None:
        raise ValueError("depth=True needs a camera: pass camera=(height, width)")
    lens = (episode_len, episode_len) if isinstance(episode_len, int) else tuple(episode_len)
    if lens[0] < 2 or lens[1] < lens[0]:
        raise ValueError(f"episode_len must be >= 2 (or a (min, max) range with min <= max), got {episode_len}")
    if root.exists() and any(root.iterdir()):
        if not overwrite:
            raise FileExistsError(
                f"{root} exists and is not empty; pick a new folder or pass overwrite=True to replace it"
            )
        shutil.rmtree(root)
    elif root.exists():
        root.rmdir()  # LeRobotDataset.create wants to make the folder itself

    rng = np.random.default_rng(seed)
    features = synthetic_features(state_dim, action_dim, camera, depth, env_state_dim, use_videos)
    ds = LeRobotDataset.create(repo_id=repo_id, fps=fps, features=features, root=root, use_videos=use_videos)

    goals = rng.uniform(-0.8, 0.8, size=(n_tasks, action_dim)).astype(np.float32)
    colors = rng.integers(0, 160, size=(n_tasks, 3)).astype(np.uint8)
    dt, gain = 0.25, 1.5
    for ep in range(episodes_per_task):
        for k in range(n_tasks):
            T = int(rng.integers(lens[0], lens[1] + 1))
            s = np.zeros(state_dim, dtype=np.float32)
            s[: min(state_dim, action_dim)] = rng.uniform(-1, 1, size=min(state_dim, action_dim))
            phase = rng.uniform(0, 2 * np.pi)
            for t in range(T):
                a = np.clip(gain * (goals[k] - _pad(s[:action_dim], action_dim)), -1, 1)
                a = (a + rng.normal(0, 0.02, size=action_dim)).astype(np.float32)
                if state_dim > action_dim:
                    s[action_dim:] = np.sin(phase + 0.3 * t + np.arange(state_dim - action_dim))
                frame = {"observation.state": s.copy(), "action": a, "task": task_text(k)}
                if env_state_dim > 0:
                    e = np.resize(goals[k], env_state_dim) + rng.normal(0, 0.01, size=env_state_dim)
                    frame["observation.environment_state"] = e.astype(np.float32)
                if camera is not None:
                    h, w = camera
                    pos = _pad(s[:2], 2)
                    frame["observation.images.front"] = _render(pos, colors[k], h, w)
                    if depth:
                        frame["observation.images.depth"] = _depth(pos, h, w)
                ds.add_frame(frame)
                n = min(state_dim, action_dim)
                s[:n] = np.clip(s[:n] + dt * a[:n], -1.5, 1.5)
            ds.save_episode()
    ds.finalize()
    logger.info("wrote synthetic dataset %s: %d episodes, %d frames", root, ds.num_episodes, ds.num_frames)
    return LeRobotDataset(repo_id, root=root)


def _pad(x: np.ndarray, n: int) -> np.ndarray:
    """``x`` zero-padded or cut to length ``n``."""
    out = np.zeros(n, dtype=np.float32)
    out[: min(n, len(x))] = x[:n]
    return out


def smooth_trajectories(n: int, length: int, dim: int = 7, seed: int = 0, n_sines: int = 2,
                        amplitude: tuple[float, float] = (0.1, 0.6)):
    """Smooth, bounded trajectories ``(n, length, dim)`` float32, like normalised arm actions.

    Each dimension is a sum of ``n_sines`` slow sines over ``t in [0, 1]``: frequency in [0.2, 1.7]
    cycles, random phase, amplitude uniform in ``amplitude``; everything from
    ``torch.Generator().manual_seed(seed)``.
    """
    import torch

    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, length)[None, :, None]
    out = torch.zeros(n, length, dim)
    lo, hi = amplitude
    for _ in range(n_sines):
        freq = torch.rand(n, 1, dim, generator=g) * 1.5 + 0.2
        phase = torch.rand(n, 1, dim, generator=g) * 2 * np.pi
        amp = torch.rand(n, 1, dim, generator=g) * (hi - lo) + lo
        out += amp * torch.sin(2 * np.pi * freq * t + phase)
    return out


__all__ += ["smooth_trajectories"]


def write_task_dataset(root: str | Path, repo_id: str, tasks: list[str], **kwargs):
    """:func:`write_synthetic_dataset` whose task ``k`` carries the text ``tasks[k]`` (e.g. an env's real task
    text) instead of ``task_text(k)``; ``n_tasks = len(tasks)``, other arguments as there."""
    global task_text
    default = task_text
    task_text = lambda k: tasks[k]  # noqa: E731 - write_synthetic_dataset reads the module's task_text
    try:
        return write_synthetic_dataset(root, repo_id, n_tasks=len(tasks), **kwargs)
    finally:
        task_text = default


__all__ += ["write_task_dataset"]
