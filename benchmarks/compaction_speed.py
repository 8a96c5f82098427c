"""Packing a recording's one-file-per-episode layout: our packer vs LeRobot's ``aggregate_datasets``.

``lerobot-histat-record`` keeps each episode in its own files while recording, then packs them
(``lerobot_histat/datasets/recording/packing.py``). This benchmark takes the first N episodes of a packed
state-only dataset (default: the demo's PickCube recording), writes them out one file per episode as a
recording leaves them, and times both packers on the same copy, in the same run:

    python benchmarks/compaction_speed.py                       # N = 100, 200, 400 of the demo's data
    python benchmarks/compaction_speed.py --episodes 50,800 --root outputs/demo/data/PickCube-v1

It prints a markdown table (seconds, and the ratio aggregate / ours) and writes ``--results`` (JSON).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

from lerobot_histat.bench.machine import cpu_model

REPO = Path(__file__).resolve().parents[1]


def unpack(src: Path, dst: Path, n: int) -> None:
    """The first ``n`` episodes of the packed dataset ``src``, one data and one metadata file per episode."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    info = json.loads((src / "meta" / "info.json").read_text())
    if any(f.get("dtype") == "video" for f in info["features"].values()):
        raise SystemExit(f"{src} has video features; this benchmark unpacks state/parquet-only datasets")
    episodes = pa.concat_tables([pq.read_table(p) for p in sorted((src / "meta" / "episodes").glob("*/*.parquet"))])
    episodes = episodes.sort_by("episode_index")
    if episodes.num_rows < n:
        raise SystemExit(f"{src} has {episodes.num_rows} episodes, fewer than the {n} asked for")
    data = pa.concat_tables([pq.read_table(p) for p in sorted((src / "data").glob("*/*.parquet"))])
    data = data.sort_by("index")  # row i is frame i: an episode is the slice its metadata names
    shutil.copytree(src / "meta", dst / "meta", ignore=shutil.ignore_patterns("episodes"))
    chunks = info["chunks_size"]
    for i in range(n):
        chunk, file = divmod(i, chunks)
        row = episodes.slice(i, 1)
        start, stop = row.column("dataset_from_index")[0].as_py(), row.column("dataset_to_index")[0].as_py()
        rows = data.slice(start, stop - start)
        path = dst / info["data_path"].format(chunk_index=chunk, file_index=file)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(rows, path)
        for name, value in (("data/chunk_index", chunk), ("data/file_index", file),
                            ("meta/episodes/chunk_index", chunk), ("meta/episodes/file_index", file)):
            j = row.schema.get_field_index(name)
            row = row.set_column(j, name, pa.array([value], type=row.schema.field(name).type))
        path = dst / f"meta/episodes/chunk-{chunk:03d}/file-{file:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(row, path)
    info.update(total_episodes=n, total_frames=int(episodes.column("length").to_numpy()[:n].sum()),
                splits={"train": f"0:{n}"})
    (dst / "meta" / "info.json").write_text(json.dumps(info, indent=4))


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", default=str(REPO / "outputs" / "demo" / "data" / "PickCube-v1"),
                   help="a packed state-only LeRobotDataset (make demo records one)")
    p.add_argument("--episodes", default="100,200,400", help="comma-separated episode counts N")
    p.add_argument("--results", default=str(REPO / "results" / "compaction_speed.json"))
    args = p.parse_args(argv)
    root = Path(args.root)
    if not (root / "meta" / "info.json").is_file():
        raise SystemExit(f"no dataset at {root}: run `make demo` first, or pass --root")

    from lerobot.datasets.aggregate import aggregate_datasets

    from lerobot_histat.datasets.recording.packing import check_packed, pack_dataset

    rows = []
    with tempfile.TemporaryDirectory(prefix="compaction_speed_") as tmp:
        for n in (int(x) for x in args.episodes.split(",")):
            src = Path(tmp) / f"unpacked{n}"
            unpack(root, src, n)
            ours_dir, theirs_dir = Path(tmp) / f"ours{n}", Path(tmp) / f"theirs{n}"
            ours = timed(lambda: (pack_dataset(src, ours_dir), check_packed(ours_dir)))
            theirs = timed(lambda: aggregate_datasets(["local/bench"], "local/bench", roots=[src],
                                                      aggr_root=theirs_dir))
            rows.append({"episodes": n, "ours_s": ours, "aggregate_datasets_s": theirs, "ratio": theirs / ours})
            print(f"N={n}: ours {ours:.1f} s, aggregate_datasets {theirs:.1f} s", file=sys.stderr, flush=True)
            for d in (src, ours_dir, theirs_dir):
                shutil.rmtree(d)

    machine = f"{cpu_model(platform.processor() or 'unknown')}, {os.cpu_count()} cores"
    lines = [f"Packing one-file-per-episode recordings of `{root}` (`benchmarks/compaction_speed.py`), {machine}:",
             "", "| episodes | ours (pack + check) | LeRobot aggregate_datasets | aggregate / ours |",
             "|---|---|---|---|"]
    lines += [f"| {r['episodes']} | {r['ours_s']:.1f} s | {r['aggregate_datasets_s']:.1f} s | {r['ratio']:.1f}x |"
              for r in rows]
    print("\n".join(lines))
    out = Path(args.results)
    out.write_text(json.dumps({"root": str(root), "machine": machine, "rows": rows,
                               "utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime())}, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
