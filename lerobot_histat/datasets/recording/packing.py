"""Packing a LeRobotDataset's many small files into few large ones, in one pass.

A recording keeps every episode in its own parquet/mp4 files (a crash loses at most one episode). This
module writes the same dataset with its data, episode metadata and videos packed into files of at most
``info.json``'s ``data_files_size_in_mb`` / ``video_files_size_in_mb``, LeRobot's usual layout.

LeRobot's ``aggregate_datasets`` would do it, but it appends each source file to the growing
destination by rereading and rewriting it (data and episode table alike), so its cost per episode grows
with the episode count (``benchmarks/compaction_speed.py`` times both). Here every source file is read
once and every destination written once: data rows stream into a ``ParquetWriter`` (one row group per
episode, as LeRobot writes them), and each packed mp4 is one ffmpeg concat of its sources. Frames,
tasks, stats and global indices are unchanged; only the file each episode points to, and the offset of
its video clips inside that file, are rewritten. Written against LeRobot's v3.0 layout;
``tests/test_record.py`` checks that the result equals ``aggregate_datasets``' on the installed LeRobot.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from lerobot_histat import compat


def _groups(sizes_mb: list[float], max_mb: float) -> list[list[int]]:
    """Consecutive source indices per destination file: a new file starts where adding the next source
    would reach ``max_mb`` (LeRobot's rotation rule); a source larger than that gets a file to itself."""
    groups: list[list[int]] = []
    total = 0.0
    for i, size in enumerate(sizes_mb):
        if groups and total + size < max_mb:
            groups[-1].append(i)
            total += size
        else:
            groups.append([i])
            total = size
    return groups


def _destinations(n: int, chunks_size: int) -> list[tuple[int, int]]:
    """(chunk, file) of the first ``n`` destination files, ``chunks_size`` files per chunk."""
    return [(i // chunks_size, i % chunks_size) for i in range(n)]


def _plan(sizes_mb: list[float], max_mb: float, chunks_size: int, source_of_episode: np.ndarray):
    """The sources of each destination file, that file's (chunk, file), and each episode's (chunk, file)."""
    groups = _groups(sizes_mb, max_mb)
    dests = _destinations(len(groups), chunks_size)
    dest_of_source = np.empty(len(sizes_mb), dtype=np.int64)
    for g, group in enumerate(groups):
        dest_of_source[group] = g
    return groups, dests, np.array(dests, dtype=np.int64)[dest_of_source[source_of_episode]]


def _read_episodes(root: Path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    paths = sorted(root.glob(compat.v3_glob("episodes")))
    if not paths:
        raise FileNotFoundError(f"{root} has no episode metadata ({compat.v3_glob('episodes')})")
    # ParquetFile.read: half the time of read_table on many small files (no dataset discovery)
    table = pa.concat_tables([pq.ParquetFile(p).read() for p in paths], promote_options="permissive")
    order = np.argsort(table.column("episode_index").to_numpy(), kind="stable")
    return table.take(order)


def _set_column(table, name: str, values):
    import pyarrow as pa

    i = table.schema.get_field_index(name)
    if i < 0:
        raise KeyError(f"the episode metadata has no column {name!r}")
    return table.set_column(i, name, pa.array(values, type=table.schema.field(name).type))


def _source_files(episodes, chunk_col: str, file_col: str) -> tuple[list[tuple[int, int]], np.ndarray]:
    """The distinct (chunk, file) pairs in episode order, and each episode's position in that list."""
    pairs = list(zip(episodes.column(chunk_col).to_pylist(), episodes.column(file_col).to_pylist(), strict=True))
    order: dict[tuple[int, int], int] = {}
    for p in pairs:
        order.setdefault(p, len(order))
    return list(order), np.array([order[p] for p in pairs], dtype=np.int64)


def _point_to(episodes, prefix: str, chunk_file: np.ndarray):
    """Set the episodes' ``<prefix>chunk_index`` / ``<prefix>file_index`` columns to ``chunk_file`` (E, 2)."""
    episodes = _set_column(episodes, prefix + "chunk_index", chunk_file[:, 0])
    return _set_column(episodes, prefix + "file_index", chunk_file[:, 1])


def _pack_data(root: Path, out: Path, info: dict, episodes):
    import pyarrow.parquet as pq
    from lerobot.datasets.io_utils import get_parquet_file_size_in_mb

    sources, source_of_episode = _source_files(episodes, "data/chunk_index", "data/file_index")
    paths = [root / info["data_path"].format(chunk_index=c, file_index=f) for c, f in sources]
    groups, dests, dest_of_episode = _plan([get_parquet_file_size_in_mb(p) for p in paths],
                                           info["data_files_size_in_mb"], info["chunks_size"], source_of_episode)
    for group, (chunk, file) in zip(groups, dests, strict=True):
        dst = out / info["data_path"].format(chunk_index=chunk, file_index=file)
        dst.parent.mkdir(parents=True, exist_ok=True)
        writer = None
        try:
            for i in group:
                parquet = pq.ParquetFile(paths[i])
                if writer is None:
                    writer = pq.ParquetWriter(dst, parquet.schema_arrow, compression="snappy", use_dictionary=True)
                for rg in range(parquet.num_row_groups):  # the source's row groups are its episodes
                    table = parquet.read_row_group(rg)
                    writer.write_table(table if table.schema.equals(writer.schema) else table.cast(writer.schema))
        finally:
            if writer is not None:
                writer.close()
    return _point_to(episodes, "data/", dest_of_episode)


def _pack_videos(root: Path, out: Path, info: dict, episodes, video_key: str):
    from lerobot.datasets.io_utils import get_file_size_in_mb
    from lerobot.datasets.video_utils import concatenate_video_files, get_video_duration_in_s

    col = f"videos/{video_key}/"
    sources, source_of_episode = _source_files(episodes, col + "chunk_index", col + "file_index")
    paths = [root / info["video_path"].format(video_key=video_key, chunk_index=c, file_index=f) for c, f in sources]
    groups, dests, dest_of_episode = _plan([get_file_size_in_mb(p) for p in paths],
                                           info["video_files_size_in_mb"], info["chunks_size"], source_of_episode)
    offset_of_source = np.zeros(len(sources))
    for group, (chunk, file) in zip(groups, dests, strict=True):
        offset = 0.0
        for i in group:  # where each source's clip starts in the packed file (as aggregate_datasets counts)
            offset_of_source[i] = offset
            offset += get_video_duration_in_s(paths[i])
        dst = out / info["video_path"].format(video_key=video_key, chunk_index=chunk, file_index=file)
        dst.parent.mkdir(parents=True, exist_ok=True)
        if len(group) == 1:
            shutil.copy2(paths[group[0]], dst)
        else:
            concatenate_video_files([paths[i] for i in group], dst, compatibility_check=True)
    shift = offset_of_source[source_of_episode]
    episodes = _point_to(episodes, col, dest_of_episode)
    for end in ("from_timestamp", "to_timestamp"):
        episodes = _set_column(episodes, col + end, episodes.column(col + end).to_numpy() + shift)
    return episodes


def _write_episodes(out: Path, episodes, chunks_size: int) -> None:
    import pyarrow.parquet as pq
    from lerobot.datasets.utils import DEFAULT_DATA_FILE_SIZE_IN_MB

    # aggregate_datasets rotates episode-metadata files at the data files' default size, too
    per_row_mb = episodes.nbytes / max(episodes.num_rows, 1) / 1024**2
    rows = max(1, int(DEFAULT_DATA_FILE_SIZE_IN_MB / max(per_row_mb, 1e-9)))
    starts = list(range(0, episodes.num_rows, rows))
    for (chunk, file), start in zip(_destinations(len(starts), chunks_size), starts, strict=True):
        part = episodes.slice(start, rows)
        part = _point_to(part, "meta/episodes/", np.full((part.num_rows, 2), (chunk, file), dtype=np.int64))
        dst = out / compat.v3_path("episodes", chunk, file)
        dst.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(part, dst)


def check_packed(root: Path) -> None:
    """Raise ``RuntimeError`` unless the data files of the dataset at ``root``, read in file order, hold
    the frames ``0 .. total_frames - 1`` once each, and every episode's rows lie in the file its metadata
    names, at its ``dataset_from_index .. dataset_to_index``."""
    import pyarrow.parquet as pq

    info = json.loads((root / "meta" / "info.json").read_text())
    episodes = _read_episodes(root)
    problems = []
    if episodes.num_rows != info["total_episodes"]:
        problems.append(f"{episodes.num_rows} episodes in meta/episodes, info.json says {info['total_episodes']}")
    files, first_row = {}, 0
    for path in sorted(root.glob(compat.v3_glob("data"))):
        t = pq.read_table(path, columns=["index", "episode_index"])
        key = compat.v3_indices(path)
        files[key] = (first_row, t.column("episode_index").to_numpy())
        if not np.array_equal(t.column("index").to_numpy(), np.arange(first_row, first_row + t.num_rows)):
            last = first_row + t.num_rows - 1
            problems.append(f"{path.relative_to(root)}: frame indices are not {first_row}..{last}")
        first_row += t.num_rows
    if first_row != info["total_frames"]:
        problems.append(f"{first_row} frames in data/, info.json says {info['total_frames']}")
    cols = ["episode_index", "data/chunk_index", "data/file_index", "dataset_from_index", "dataset_to_index"]
    for ep, chunk, file, start, stop in zip(*(episodes.column(c).to_pylist() for c in cols), strict=True):
        offset, rows = files.get((chunk, file), (None, None))
        if rows is None or not (offset <= start < stop <= offset + len(rows)) or \
                not np.all(rows[start - offset:stop - offset] == ep):
            problems.append(f"episode {ep}: frames {start}..{stop - 1} are not in data file {chunk}/{file}")
            break
    if problems:
        raise RuntimeError(f"dataset files at {root} are inconsistent: " + "; ".join(problems))


def pack_dataset(root: Path, out: Path) -> None:
    """Write the dataset at ``root`` to the new folder ``out`` with its files packed (module docstring).

    Everything outside ``data/``, ``videos/`` and ``meta/episodes/`` (info, stats, tasks, our own
    sidecar files) is copied unchanged.
    """
    root, out = Path(root), Path(out)
    if out.exists():
        raise FileExistsError(f"{out} exists; packing writes a new folder")
    info = json.loads((root / "meta" / "info.json").read_text())
    skip = {root / compat.v3_dir("data"), root / compat.v3_dir("video", video_key="*"), root / compat.v3_dir("episodes")}
    shutil.copytree(root, out, ignore=lambda d, names: [n for n in names if Path(d) / n in skip])
    episodes = _read_episodes(root)
    episodes = _pack_data(root, out, info, episodes)
    for key, feature in info["features"].items():
        if feature.get("dtype") == "video":
            episodes = _pack_videos(root, out, info, episodes, key)
    _write_episodes(out, episodes, info["chunks_size"])
