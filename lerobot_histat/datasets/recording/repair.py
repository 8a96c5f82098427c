"""Repairing what an interrupted recording leaves in the dataset root (nothing is deleted)."""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_histat import compat

from lerobot_histat.datasets.recording.dataset_root import INTERRUPTED_DIR

logger = logging.getLogger(__name__)


def set_aside(root: Path, path: Path, stamp: str) -> Path:
    """Move ``path`` (inside ``root``) to ``root/.interrupted/<stamp>/``, keeping its relative path."""
    dest = root / INTERRUPTED_DIR / stamp / path.relative_to(root)
    dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.move(str(path), str(dest))
    return dest


def parquet_readable(path: Path) -> bool:
    import pyarrow.parquet as pq

    try:
        pq.read_metadata(path)
        return True
    except Exception:  # noqa: BLE001  (a footerless file raises ArrowInvalid / OSError)
        return False


def unflatten_episode_stats(row: dict[str, Any]) -> dict[str, dict[str, np.ndarray]]:
    """``{"stats/<feature>/<stat>": value}`` columns of an episode row -> ``{feature: {stat: array}}``."""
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
            actions.append(f"set aside temp folder {tmp.name} -> {set_aside(root, tmp, stamp)}")
    if (root / "images").is_dir():  # staging frames of an episode in flight
        actions.append(f"set aside staging images -> {set_aside(root, root / 'images', stamp)}")

    ep_files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    for path in ep_files:
        if not parquet_readable(path):
            actions.append(f"set aside unreadable episode metadata {path.relative_to(root)}")
            set_aside(root, path, stamp)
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
            data = root / compat.v3_path("data", int(row["data/chunk_index"]), int(row["data/file_index"]))
            if not parquet_readable(data):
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
            write_stats(aggregate_stats([unflatten_episode_stats(r) for r in episodes.to_dict("records")]), root)
        elif (root / "meta" / "stats.json").exists():
            (root / "meta" / "stats.json").unlink()  # a copy was set aside above
    for a in actions:
        logger.warning("recovering %s: %s", root, a)
    return actions
