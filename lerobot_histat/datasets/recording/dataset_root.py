"""The dataset root folder: what it holds, and whether a new recording may write into it."""

from __future__ import annotations

from pathlib import Path

from lerobot_histat import compat

from lerobot_histat.datasets import features as ft

#: our attempt counters, inside the dataset (see ``seeds.py``)
SIDECAR = "meta/histat_recording.json"
#: where files set aside by a repair go (nothing is ever deleted)
INTERRUPTED_DIR = ".interrupted"


class DatasetMismatchError(ValueError):
    """The root already holds a dataset that the new recording does not fit."""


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


def check_compatible(root: Path, features: dict, fps: int, robot_type: str) -> None:
    """Raise :class:`DatasetMismatchError` when the dataset at ``root`` is not what we would write."""
    from lerobot.datasets.io_utils import load_info

    try:
        info = load_info(root)
    except ValueError as e:  # json.JSONDecodeError: an info.json cut short by a write LeRobot did in place
        raise DatasetMismatchError(
            f"--root {root}: meta/info.json is not valid JSON ({e}), so the dataset cannot be opened; nothing "
            "was written. It was probably cut short by an interrupted write outside lerobot-histat-record (which "
            "writes it atomically). Restore it from a copy, or record into a new --root."
        ) from None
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


def data_file_count(root: Path) -> int:
    """Number of parquet data files (one per episode while recording, few after compaction)."""
    return len(list(root.glob(compat.v3_glob("data"))))
