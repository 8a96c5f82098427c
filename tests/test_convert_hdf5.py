"""Tests of ``lerobot-histat-convert`` on small robomimic-style HDF5 files written here with h5py."""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from lerobot_histat.datasets import convert_hdf5 as conv

GRIPPER_DIMS = {"Panda": 2, "UR5e": 6}


def write_robomimic(path: Path, env_name: str = "Lift", robot: str = "UR5e", n_demos: int = 2, cams=("agentview",),
                    depth: bool = True, lang: list[str] | None = None, drop: str | None = None, seed: int = 0,
                    control_freq: int = 20) -> dict:
    """A robomimic-layout file; returns the arrays written, per demo, for comparison."""
    rng = np.random.default_rng(seed)
    written = {}
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps(
            {"env_name": env_name, "type": 1,
             "env_kwargs": {"robots": [robot], "control_freq": control_freq, "camera_names": list(cams)}}
        )
        total = 0
        for d in range(n_demos):
            n = 5 + 2 * d
            total += n
            g = data.create_group(f"demo_{d}")
            g.attrs["num_samples"] = n
            if lang:
                g.attrs["ep_meta"] = json.dumps({"lang": lang[d], "layout_id": 3})
            arrays = {
                "actions": rng.uniform(-1, 1, (n, 7)).astype(np.float32),
                "obs/robot0_eef_pos": rng.normal(size=(n, 3)).astype(np.float64),
                "obs/robot0_eef_quat": rng.normal(size=(n, 4)).astype(np.float32),
                "obs/robot0_gripper_qpos": rng.normal(size=(n, GRIPPER_DIMS[robot])).astype(np.float64),
                "obs/object": rng.normal(size=(n, 10)).astype(np.float64),
                "obs/robot0_joint_pos": rng.normal(size=(n, 6)).astype(np.float64),
                "states": rng.normal(size=(n, 32)),
                "rewards": np.zeros(n),
                "dones": np.zeros(n, np.int64),
            }
            for cam in cams:
                arrays[f"obs/{cam}_image"] = rng.integers(0, 256, (n, 8, 8, 3), dtype=np.uint8)
                if depth:
                    arrays[f"obs/{cam}_depth"] = rng.uniform(0, 1, (n, 8, 8, 1)).astype(np.float32)
            for key, arr in arrays.items():
                if key != drop:
                    g.create_dataset(key, data=arr)
            written[f"demo_{d}"] = arrays
        data.attrs["total"] = total
    return written


def read_back(root: Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("local/conv", root=root)


def episode_rows(ds, ep: int) -> tuple[int, int]:
    e = ds.meta.episodes[ep]
    return int(e["dataset_from_index"]), int(e["dataset_to_index"])


def test_round_trip_values_equal_hdf5(tmp_path):
    src = tmp_path / "lift_ur5e.hdf5"
    written = write_robomimic(src, robot="UR5e", cams=("agentview", "robot0_eye_in_hand"))
    root = tmp_path / "out"
    conv.convert(conv.ConvertConfig(inputs=[str(src)], root=str(root), repo_id="local/conv", use_videos=False,
                                    use_depth=True))
    ds = read_back(root)
    assert ds.num_episodes == 2 and ds.fps == 20 and ds.meta.robot_type == "UR5e"
    assert ds.features["observation.state"]["shape"] == (3 + 4 + 6,)
    assert ds.features["observation.state"]["names"][:4] == ["robot0_eef_pos_0", "robot0_eef_pos_1",
                                                            "robot0_eef_pos_2", "robot0_eef_quat_0"]
    assert list(ds.meta.tasks.index) == ["pick up the red cube and lift it"]
    for ep, demo in enumerate(["demo_0", "demo_1"]):
        a = written[demo]
        lo, hi = episode_rows(ds, ep)
        assert hi - lo == len(a["actions"])
        rows = [ds[i] for i in range(lo, hi)]
        state = np.concatenate([a["obs/robot0_eef_pos"], a["obs/robot0_eef_quat"], a["obs/robot0_gripper_qpos"]], 1)
        np.testing.assert_array_equal(np.stack([r["observation.state"].numpy() for r in rows]), state.astype(np.float32))
        np.testing.assert_array_equal(np.stack([r["action"].numpy() for r in rows]), a["actions"])
        np.testing.assert_array_equal(np.stack([r["observation.environment_state"].numpy() for r in rows]),
                                      a["obs/object"].astype(np.float32))
        img = np.stack([(r["observation.images.robot0_eye_in_hand"].permute(1, 2, 0).numpy() * 255).round()
                        for r in rows]).astype(np.uint8)
        np.testing.assert_array_equal(img, a["obs/robot0_eye_in_hand_image"])
        depth = np.stack([(r["observation.images.agentview_depth"].numpy() * 255).round() for r in rows]).astype(np.uint8)
        expected = np.rint(a["obs/agentview_depth"][..., 0] * 255).astype(np.uint8)
        for c in range(3):
            np.testing.assert_array_equal(depth[:, c], expected)
    side = json.loads((root / conv.SIDECAR).read_text())
    assert [e["demo"] for e in side["episodes"]] == ["demo_0", "demo_1"]


def test_several_files_become_several_tasks_and_ep_meta_lang_wins(tmp_path):
    a = tmp_path / "lift.hdf5"
    b = tmp_path / "stack.hdf5"
    c = tmp_path / "kitchen.hdf5"
    write_robomimic(a, "Lift", "Panda", cams=(), depth=False, seed=1)
    write_robomimic(b, "Stack", "Panda", cams=(), depth=False, seed=2)
    write_robomimic(c, "PnPCounterToCab", "Panda", cams=(), depth=False, seed=3,
                    lang=["pick the apple from the counter and place it in the cabinet", "open the drawer"])
    root = tmp_path / "out"
    conv.convert(conv.ConvertConfig(inputs=[str(a), str(b), str(c)], root=str(root), repo_id="local/conv",
                                    tasks=["lift it", "stack it", "ignored: ep_meta lang wins"]))
    ds = read_back(root)
    assert ds.num_episodes == 6
    assert list(ds.meta.tasks.index) == ["lift it", "stack it",
                                         "pick the apple from the counter and place it in the cabinet", "open the drawer"]
    per_ep = [int(ds[episode_rows(ds, e)[0]]["task_index"]) for e in range(6)]
    assert per_ep == [0, 0, 1, 1, 2, 3]
    assert "observation.images.agentview" not in ds.features


def test_video_storage_and_default_cameras(tmp_path):
    src = tmp_path / "lift.hdf5"
    write_robomimic(src, robot="Panda", n_demos=1, cams=("agentview",), depth=False)
    # 8x8 frames are too small for the AV1 encoder; make them 64x64
    with h5py.File(src, "r+") as f:
        g = f["data/demo_0/obs"]
        img = g["agentview_image"][()]
        del g["agentview_image"]
        g.create_dataset("agentview_image", data=np.kron(img, np.ones((1, 8, 8, 1), np.uint8)))
    root = tmp_path / "out"
    conv.convert(conv.ConvertConfig(inputs=[str(src)], root=str(root), repo_id="local/conv", use_videos=True))
    ds = read_back(root)
    assert ds.features["observation.images.agentview"]["dtype"] == "video"
    assert tuple(ds[0]["observation.images.agentview"].shape) == (3, 64, 64)


@pytest.mark.parametrize(
    "drop, message",
    [
        ("actions", "missing dataset 'actions'"),
        ("obs/robot0_eef_quat", "missing 'obs/robot0_eef_quat' (needed for observation.state)"),
        ("obs/object", "missing 'obs/object' (needed for observation.environment_state)"),
        ("obs/agentview_image", "missing 'obs/agentview_image'"),
    ],
)
def test_missing_keys_are_named_and_nothing_is_written(tmp_path, drop, message):
    src = tmp_path / "bad.hdf5"
    write_robomimic(src, cams=("agentview",), depth=False, drop=drop)
    root = tmp_path / "out"
    cfg = conv.ConvertConfig(inputs=[str(src)], root=str(root), repo_id="local/conv", cameras=["agentview"])
    with pytest.raises(conv.HDF5FormatError) as err:
        conv.convert(cfg)
    assert message in str(err.value)
    assert "obs keys present" in str(err.value) or "expected robomimic layout" in str(err.value)
    assert not root.exists()


def test_other_bad_inputs(tmp_path):
    root = tmp_path / "out"
    no_data = tmp_path / "raw.hdf5"
    with h5py.File(no_data, "w") as f:
        f.create_group("something_else")
    with pytest.raises(conv.HDF5FormatError, match="missing group '/data'"):
        conv.convert(conv.ConvertConfig(inputs=[str(no_data)], root=str(root)))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        conv.convert(conv.ConvertConfig(inputs=[str(tmp_path / "nope.hdf5")], root=str(root)))
    panda, ur5e = tmp_path / "p.hdf5", tmp_path / "u.hdf5"
    write_robomimic(panda, robot="Panda", cams=(), depth=False)
    write_robomimic(ur5e, robot="UR5e", cams=(), depth=False)
    with pytest.raises(conv.HDF5FormatError, match="different robots"):
        conv.convert(conv.ConvertConfig(inputs=[str(panda), str(ur5e)], root=str(root)))
    with pytest.raises(ValueError, match="one per file"):
        conv.ConvertConfig(inputs=[str(panda)], tasks=["a", "b"])
    assert not root.exists()


def test_existing_root_is_never_overwritten(tmp_path, monkeypatch, capsys):
    src = tmp_path / "lift.hdf5"
    write_robomimic(src, cams=(), depth=False)
    root = tmp_path / "out"
    conv.convert(conv.ConvertConfig(inputs=[str(src)], root=str(root), repo_id="local/conv"))
    digest = hashlib.sha256(b"".join(p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file())).hexdigest()
    monkeypatch.setattr(sys, "argv", ["lerobot-histat-convert", f"--inputs=[{src}]", f"--root={root}"])
    with pytest.raises(SystemExit) as err:
        conv.main()
    assert "already exists and is not empty" in str(err.value)
    after = hashlib.sha256(b"".join(p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file())).hexdigest()
    assert after == digest


def test_bad_values_found_while_writing_leave_no_half_dataset(tmp_path):
    src = tmp_path / "float_images.hdf5"
    write_robomimic(src, n_demos=2, cams=("agentview",), depth=False)
    with h5py.File(src, "r+") as f:  # demo_1's frames are float 0..255: detectable only when read
        g = f["data/demo_1/obs"]
        img = g["agentview_image"][()].astype(np.float32)
        del g["agentview_image"]
        g.create_dataset("agentview_image", data=img)
    root = tmp_path / "out"
    root.mkdir()
    with pytest.raises(conv.HDF5FormatError, match="expected uint8, or float in"):
        conv.convert(conv.ConvertConfig(inputs=[str(src)], root=str(root), use_videos=False))
    assert root.is_dir() and not any(root.iterdir()), "the empty folder is left as it was"
