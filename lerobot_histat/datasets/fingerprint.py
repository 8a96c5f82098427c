"""A LeRobotDataset's fingerprint: its episode and frame counts and one sha256 over its files.

The digest covers every file under ``meta/`` and ``data/`` (LeRobot's metadata and parquet files; videos
are left out, they are decoded from the same episodes): each file's path relative to the root, its size and
its bytes, in sorted path order. Hidden files and folders (``.interrupted/``, a recorder's temporary files,
the suite's ``.suite_recorded.json`` beside ``meta/``) are not part of the dataset and are skipped. Two
datasets with the same digest are byte-identical in those files; a re-recorded or re-packed dataset with
the same episodes may still differ (parquet layout), so compare episode counts too.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

__all__ = ["FINGERPRINTED_DIRS", "dataset_fingerprint"]

FINGERPRINTED_DIRS = ("meta", "data")
_CHUNK = 1 << 20


def _files(root: Path) -> list[Path]:
    out = []
    for top in FINGERPRINTED_DIRS:
        base = root / top
        if not base.is_dir():
            continue
        for p in base.rglob("*"):
            rel = p.relative_to(root)
            if p.is_file() and not any(part.startswith(".") for part in rel.parts):
                out.append(p)
    return sorted(out, key=lambda p: p.relative_to(root).as_posix())


def dataset_fingerprint(root: str | Path) -> dict:
    """``{"episodes", "frames", "files", "sha256"}`` of the LeRobotDataset at ``root``.

    ``episodes`` and ``frames`` are ``meta/info.json``'s ``total_episodes`` and ``total_frames``;
    ``FileNotFoundError`` when there is no ``meta/info.json``.
    """
    root = Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise FileNotFoundError(f"no LeRobotDataset at {root} (meta/info.json missing)")
    info = json.loads(info_path.read_text())
    digest = hashlib.sha256()
    files = _files(root)
    for p in files:
        rel = p.relative_to(root).as_posix().encode()
        digest.update(len(rel).to_bytes(8, "little") + rel + p.stat().st_size.to_bytes(8, "little"))
        with open(p, "rb") as f:
            while block := f.read(_CHUNK):
                digest.update(block)
    return {"episodes": int(info.get("total_episodes", 0)), "frames": int(info.get("total_frames", 0)),
            "files": len(files), "sha256": digest.hexdigest()}
