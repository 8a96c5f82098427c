"""Packing the one-file-per-episode checkpoints of a recording into LeRobot's usual large files.

Reading a dataset of many small files is slow, so a run that completes every task rewrites the root with
:func:`~lerobot_histat.datasets.recording.packing.pack_dataset` (LeRobot's layout, in linear time): in a
copy beside the root, checked, then swapped in by two renames. An interruption at any point leaves the
original or the compacted dataset; :func:`recover_compaction` sorts it out on the next run.
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

from lerobot_histat import compat
from lerobot_histat.datasets.recording.dataset_root import data_file_count
from lerobot_histat.datasets.recording.packing import check_packed, pack_dataset

logger = logging.getLogger(__name__)


def compaction_paths(root: Path) -> tuple[Path, Path]:
    """(the copy being built, the original while it is being swapped out), both beside ``root``."""
    return root.parent / f".{root.name}.compacting", root.parent / f".{root.name}.precompact"


def recover_compaction(root: Path) -> None:
    """Finish or undo a compaction that was interrupted (see :func:`compact_dataset`)."""
    tmp, old = compaction_paths(root)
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


def compact_dataset(root: Path) -> bool:
    """Rewrite the dataset at ``root`` into few large files (:func:`pack_dataset`).

    The copy is built beside ``root``, checked (:func:`check_packed`), then swapped in with two
    renames; an interruption at any point leaves either the original or the compacted dataset, which
    :func:`recover_compaction` sorts out on the next run. Returns False when there was nothing to do.
    """
    if data_file_count(root) <= 1:
        return False
    # Resolved before anything changes: the cache must be cleared after the swap (see below).
    decoder_cache = compat.video_decoder_cache()
    recover_compaction(root)
    tmp, old = compaction_paths(root)
    logger.info("compacting %s (%d data files)", root, data_file_count(root))
    try:
        pack_dataset(root, tmp)
        check_packed(tmp)
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)  # the original was never touched
        if isinstance(e, RuntimeError):
            raise RuntimeError(f"compaction of {root} failed, the original is kept unchanged: {e}") from e
        raise
    os.replace(root, old)
    os.replace(tmp, root)
    shutil.rmtree(old)
    # LeRobot's decoders are cached by path, and the paths now hold other videos.
    decoder_cache.clear()
    return True
