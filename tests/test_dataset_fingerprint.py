"""``lerobot_histat.datasets.fingerprint``: episode count and one sha256 over a dataset's meta/ and data/ files."""

from __future__ import annotations

import shutil

import pytest

from lerobot_histat.datasets.fingerprint import dataset_fingerprint


def test_fingerprint_counts_episodes_and_changes_with_any_data_or_meta_byte(tmp_path):
    from lerobot_histat.datasets.synthetic import write_synthetic_dataset

    root = tmp_path / "ds"
    write_synthetic_dataset(root, "local/fp", n_tasks=2, episodes_per_task=2, episode_len=5, camera=None)
    fp = dataset_fingerprint(root)
    assert fp["episodes"] == 4 and fp["frames"] == 20 and fp["files"] >= 3 and len(fp["sha256"]) == 64
    assert dataset_fingerprint(root) == fp  # reading it changes nothing

    # a copy elsewhere has the same fingerprint (paths are relative to the root); hidden files, the
    # suite's marker beside meta/ and videos are not part of it
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    (copy / ".suite_recorded.json").write_text("{}")
    (copy / "meta" / ".info.json.123.tmp").write_text("half")
    (copy / "videos").mkdir()
    (copy / "videos" / "x.mp4").write_bytes(b"\0")
    assert dataset_fingerprint(copy) == fp

    parquet = next((copy / "data").rglob("*.parquet"))
    parquet.write_bytes(parquet.read_bytes() + b"\0")
    assert dataset_fingerprint(copy)["sha256"] != fp["sha256"]
    shutil.rmtree(copy)
    shutil.copytree(root, copy)
    (copy / "meta" / "extra.json").write_text("{}")
    assert dataset_fingerprint(copy)["sha256"] != fp["sha256"]

    with pytest.raises(FileNotFoundError, match="meta/info.json"):
        dataset_fingerprint(tmp_path / "missing")
