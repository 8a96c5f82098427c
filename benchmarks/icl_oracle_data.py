"""The oracle baseline's data: a CubeToZone dataset with the pair's one-hots appended to the environment state.

The oracle of the in-context table sees the task in its observation (``--env.task_in_state=true`` at
evaluation: cube one-hot (3) then zone one-hot (3) after the 48 object values). Re-simulating the recording
with that option would give the same trajectories (the experts read privileged state, not the observation),
so this copies the recorded episodes and appends the one-hots of each episode's task instead.

    python benchmarks/icl_oracle_data.py --src outputs/icl/data/train --dst outputs/icl/data/train_oracle
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lerobot_histat.envs.families.cube_to_zone import CUBE_TO_ZONE

ENV = "observation.environment_state"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--src", required=True)
    p.add_argument("--src_repo_id", default="local/icl_train")
    p.add_argument("--dst", required=True)
    p.add_argument("--dst_repo_id", default="local/icl_train_oracle")
    a = p.parse_args(argv)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    src = LeRobotDataset(a.src_repo_id, root=a.src)
    if any(k.startswith("observation.images") for k in src.meta.features):
        raise SystemExit("state-only datasets only (the oracle table runs on state observations)")
    dst_root = Path(a.dst)
    if dst_root.exists():
        shutil.rmtree(dst_root)  # derived data: rebuilt whole, never appended to
    features = {k: dict(v) for k, v in src.meta.features.items()
                if k not in ("timestamp", "frame_index", "episode_index", "index", "task_index")}
    names = list((features[ENV].get("names") or [f"env_{i}" for i in range(features[ENV]["shape"][0])]))
    features[ENV]["shape"] = (features[ENV]["shape"][0] + len(CUBE_TO_ZONE.one_hot_names),)
    features[ENV]["names"] = names + CUBE_TO_ZONE.one_hot_names
    dst = LeRobotDataset.create(a.dst_repo_id, fps=src.meta.fps, features=features, root=dst_root,
                                robot_type=src.meta.robot_type, use_videos=False)
    cols = src.hf_dataset.with_format("numpy")[:]
    eps = src.meta.episodes.with_format("numpy")
    keys = [k for k in features if k != ENV]
    for e in tqdm(range(src.meta.total_episodes), desc="episodes"):
        start, end = int(eps["dataset_from_index"][e]), int(eps["dataset_to_index"][e])
        task = str(eps["tasks"][e][0])
        hot = CUBE_TO_ZONE.one_hots(CUBE_TO_ZONE.by_description(task))
        for i in range(start, end):
            frame = {k: np.asarray(cols[k][i], dtype=np.float32) for k in keys}
            frame[ENV] = np.concatenate([np.asarray(cols[ENV][i], dtype=np.float32), hot])
            frame["task"] = task
            dst.add_frame(frame)
        dst.save_episode()
    dst.finalize()
    print(f"wrote {dst.meta.total_episodes} episodes to {dst_root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
