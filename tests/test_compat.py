"""Every piece of ``lerobot_histat/compat.py`` against the installed LeRobot, and the version guard.

When a LeRobot release moves one of the internals we rely on, the failure shows up here, one test per
piece, instead of deep inside a recording.
"""

from __future__ import annotations

import importlib
import inspect
import json
from pathlib import Path

import numpy as np
import pytest

from lerobot_histat import compat

STATE_FEATURES = {
    "observation.state": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
    "action": {"dtype": "float32", "shape": (2,), "names": ["dx", "dy"]},
}
VIDEO_FEATURES = {
    **STATE_FEATURES,
    "observation.images.cam": {"dtype": "video", "shape": (64, 64, 3), "names": ["height", "width", "channels"]},
}


def _add_episode(ds, episode: int, n_frames: int = 4) -> None:
    for t in range(n_frames):
        frame = {
            "observation.state": np.array([episode, t], np.float32),
            "action": np.array([t, -t], np.float32),
            "task": f"task {episode % 2}",
        }
        if "observation.images.cam" in ds.features:
            frame["observation.images.cam"] = np.full((64, 64, 3), 40 * t, np.uint8)
        ds.add_frame(frame)
    ds.save_episode()


def _write_dataset(root: Path, n_episodes: int, features: dict = STATE_FEATURES):
    """A dataset with one file per episode, written the way the recorder does (finalize + resume)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset.create("local/compat", fps=10, features=features, root=root, use_videos=True)
    for episode in range(n_episodes):
        if episode:
            ds = LeRobotDataset.resume("local/compat", root=root)
        _add_episode(ds, episode)
        ds.finalize()
    return root


# -- the version guard ---------------------------------------------------------------------------------
def test_installed_lerobot_is_the_supported_series():
    assert compat.installed_lerobot_version().startswith("0.6.")
    assert compat.version_problem() is None


@pytest.mark.parametrize("version", ["0.6.0", "0.6.1", "0.6.7.dev0"])
def test_every_0_6_release_is_supported(version):
    assert compat.version_problem(version) is None


@pytest.mark.parametrize("version", ["0.7.0", "0.5.2", "1.0.0", "not-a-version"])
def test_version_guard_names_the_version_the_range_and_the_fix(version):
    message = compat.version_problem(version)
    assert message is not None
    assert f"lerobot {version} is installed" in message
    assert "0.6.x" in message
    assert "pip install 'lerobot==0.6.1'" in message and "report" in message


def test_unsupported_version_warns_once_at_use(monkeypatch):
    monkeypatch.setattr(compat, "installed_lerobot_version", lambda: "0.7.0")
    with pytest.warns(compat.LeRobotVersionWarning, match="lerobot 0.7.0 is installed"):
        compat.warn_if_unsupported_version()


def test_missing_internal_names_lerobot_version_the_name_and_the_fix():
    with pytest.raises(compat.LeRobotCompatError) as err:
        compat.require("lerobot.datasets.video_utils", "_no_such_cache")
    text = str(err.value)
    assert f"lerobot {compat.installed_lerobot_version()} has no lerobot.datasets.video_utils._no_such_cache" in text
    assert "pip install 'lerobot==0.6.1'" in text
    with pytest.raises(compat.LeRobotCompatError, match="has no module lerobot.no_such_module"):
        compat.require("lerobot.no_such_module", "anything")


# -- resume_dataset ----------------------------------------------------------------------------------
def test_episode_reader_gives_lerobots_rows_and_columns(tmp_path):
    from lerobot.datasets.io_utils import load_episodes

    root = _write_dataset(tmp_path / "ds", n_episodes=3)
    assert len(list((root / "meta" / "episodes").glob("*/*.parquet"))) == 3, "one metadata file per episode"
    ours = compat.read_episode_metadata(root).to_pandas()
    lerobots = load_episodes(root).to_pandas()
    assert list(ours.columns) == list(lerobots.columns) and not any(c.startswith("stats/") for c in ours)
    assert len(ours) == 3
    for column in ("episode_index", "length", "dataset_from_index", "dataset_to_index",
                   "data/chunk_index", "data/file_index"):
        np.testing.assert_array_equal(ours[column].to_numpy(), lerobots[column].to_numpy())
    assert [list(t) for t in ours["tasks"]] == [list(t) for t in lerobots["tasks"]]


def test_resume_dataset_reads_episodes_through_our_reader_and_restores_lerobot(tmp_path, monkeypatch):
    from lerobot.datasets import dataset_metadata, io_utils
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = _write_dataset(tmp_path / "ds", n_episodes=2)
    calls = []
    reader = compat.read_episode_metadata

    def counting_reader(local_dir):
        calls.append(Path(local_dir))
        return reader(local_dir)

    monkeypatch.setattr(compat, "read_episode_metadata", counting_reader)
    ds = compat.resume_dataset("local/compat", root=root)
    assert calls == [root], "LeRobotDatasetMetadata no longer loads episodes through dataset_metadata.load_episodes"
    assert dataset_metadata.load_episodes is io_utils.load_episodes, "LeRobot's own loader must be put back"
    assert ds.meta.total_episodes == 2
    _add_episode(ds, 2)
    ds.finalize()
    back = LeRobotDataset("local/compat", root=root)
    assert back.num_episodes == 3 and len(back) == 12


def test_resume_dataset_without_lerobots_binding_fails_clearly(tmp_path, monkeypatch):
    from lerobot.datasets import dataset_metadata

    root = _write_dataset(tmp_path / "ds", n_episodes=1)
    monkeypatch.delattr(dataset_metadata, "load_episodes")
    with pytest.raises(compat.LeRobotCompatError, match="lerobot.datasets.dataset_metadata.load_episodes"):
        compat.resume_dataset("local/compat", root=root)


# -- crash-safe metadata writes ---------------------------------------------------------------------------
def test_lerobots_own_json_write_truncates_in_place_and_ours_keeps_the_old_file(tmp_path):
    """The failure the swap exists for: a write that dies half-way (here json.dump meeting an object it cannot
    serialise, after writing the first keys) leaves LeRobot's file cut short, ours the previous content."""
    from lerobot.datasets import io_utils

    path = tmp_path / "meta" / "info.json"
    half_written = {"total_episodes": 3, "unserialisable": object()}
    for writer, survives in ((io_utils.write_json, False), (compat.write_json_atomically, True)):
        io_utils.write_json({"total_episodes": 2}, path)
        with pytest.raises(TypeError):
            writer(half_written, path)
        text = path.read_text()
        if survives:
            assert json.loads(text) == {"total_episodes": 2}
        else:
            with pytest.raises(json.JSONDecodeError):
                json.loads(text)
    assert sorted(p.name for p in path.parent.iterdir()) == ["info.json"], "no temporary file may be left"
    compat.write_json_atomically({"b": [1.5], "a": "é"}, path)
    expected = tmp_path / "lerobot.json"
    io_utils.write_json({"b": [1.5], "a": "é"}, expected)
    assert path.read_bytes() == expected.read_bytes(), "the same bytes LeRobot writes"
    assert path.stat().st_mode == expected.stat().st_mode, "and the same file mode"


def test_atomic_metadata_writes_route_lerobots_info_stats_and_tasks_writes_and_restore_them(tmp_path, monkeypatch):
    from lerobot.datasets import dataset_metadata, io_utils
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    written = []
    json_writer, tasks_writer = compat.write_json_atomically, compat.write_tasks_atomically
    monkeypatch.setattr(compat, "write_json_atomically",
                        lambda data, fpath: (written.append(Path(fpath).name), json_writer(data, fpath)))
    monkeypatch.setattr(compat, "write_tasks_atomically",
                        lambda tasks, root: (written.append("tasks.parquet"), tasks_writer(tasks, root)))
    originals = io_utils.write_json, dataset_metadata.write_tasks
    root = tmp_path / "ds"
    with compat.atomic_metadata_writes():
        ds = LeRobotDataset.create("local/compat", fps=10, features=STATE_FEATURES, root=root, use_videos=True)
        _add_episode(ds, 0)
        ds.finalize()
    assert {"info.json", "stats.json", "tasks.parquet"} <= set(written), (
        f"LeRobot no longer writes its metadata through the swapped bindings (saw {written})")
    assert (io_utils.write_json, dataset_metadata.write_tasks) == originals, "LeRobot's writers must be put back"
    back = LeRobotDataset("local/compat", root=root)
    assert back.num_episodes == 1 and len(back) == 4 and list(back.meta.tasks.index) == ["task 0"]


def test_atomic_metadata_writes_without_lerobots_binding_fails_clearly(monkeypatch):
    from lerobot.datasets import io_utils

    monkeypatch.delattr(io_utils, "write_json")
    with pytest.raises(compat.LeRobotCompatError, match="lerobot.datasets.io_utils.write_json"):
        with compat.atomic_metadata_writes():
            pass


# -- the v3 file layout ------------------------------------------------------------------------------------
def test_v3_layout_helpers_name_the_files_lerobot_writes(tmp_path):
    root = _write_dataset(tmp_path / "ds", n_episodes=2)
    for kind in ("data", "episodes"):
        files = sorted(root.glob(compat.v3_glob(kind)))
        assert files, f"no {kind} file matched {compat.v3_glob(kind)}"
        assert all(f.relative_to(root).as_posix().startswith(compat.v3_dir(kind) + "/") for f in files)
        for f in files:
            assert compat.v3_path(kind, *compat.v3_indices(f)) == f.relative_to(root).as_posix()
    # every parquet file LeRobot wrote is one of the two kinds
    assert {f for f in root.rglob("*.parquet") if f.name != "tasks.parquet"} == {
        *root.glob(compat.v3_glob("data")), *root.glob(compat.v3_glob("episodes"))}


def test_v3_layout_without_lerobots_templates_fails_clearly(monkeypatch):
    from lerobot.datasets import utils

    monkeypatch.delattr(utils, "DEFAULT_DATA_PATH")
    with pytest.raises(compat.LeRobotCompatError, match="lerobot.datasets.utils.DEFAULT_DATA_PATH"):
        compat.v3_glob("data")
    with pytest.raises(compat.LeRobotCompatError, match="chunk-NNN/file-NNN"):
        compat.v3_indices(Path("data/episode_000001.parquet"))


# -- lerobot-train's log line -------------------------------------------------------------------------------
def test_train_log_windows_reads_the_line_lerobots_metrics_tracker_writes():
    """Built with LeRobot's own MetricsTracker and meters, as lerobot_train.py builds them: a change of its
    format fails here, not silently in a benchmark."""
    from lerobot.utils.logging_utils import AverageMeter, MetricsTracker

    meters = {"loss": AverageMeter("loss", ":.3f"), "grad_norm": AverageMeter("grdn", ":.3f"),
              "lr": AverageMeter("lr", ":0.1e"), "update_s": AverageMeter("updt_s", ":.3f", reduction="max"),
              "dataloading_s": AverageMeter("data_s", ":.3f", reduction="max"),
              "samples_per_s": AverageMeter("smp/s", ":.0f")}
    tracker = MetricsTracker(16, 50_000, 1_000, meters, initial_step=1_999)
    tracker.step()
    tracker.update_s, tracker.dataloading_s, tracker.loss = 0.25, 0.01, 0.5
    line = str(tracker)
    assert compat.train_log_windows(f"Training: 10%|#|\r{line}\n") == [{"step": 2000, "updt_s": 0.25, "data_s": 0.01}]


# -- ACT's latent input ----------------------------------------------------------------------------------------
def test_act_latent_input_layer_is_the_one_act_feeds_its_latent_through():
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACT

    cfg = ACTConfig(use_vae=False, dim_model=16, n_heads=2, dim_feedforward=32, n_encoder_layers=1,
                    n_decoder_layers=1, chunk_size=2, n_action_steps=2)
    cfg.input_features = {"observation.state": PolicyFeature(FeatureType.STATE, (3,)),
                          "observation.environment_state": PolicyFeature(FeatureType.ENV, (2,))}
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (4,))}
    act = ACT(cfg)
    seen = []
    compat.act_latent_input_layer(act).register_forward_pre_hook(lambda m, args: seen.append(args[0].shape))
    act({"observation.state": torch.zeros(2, 3), "observation.environment_state": torch.zeros(2, 2)})
    assert seen == [torch.Size([2, cfg.latent_dim])]
    with pytest.raises(compat.LeRobotCompatError, match="encoder_latent_input_proj"):
        compat.act_latent_input_layer(torch.nn.Module())


# -- video_decoder_cache -----------------------------------------------------------------------------
def test_video_decoder_cache_is_the_one_lerobot_decodes_through(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = _write_dataset(tmp_path / "vid", n_episodes=1, features=VIDEO_FEATURES)
    cache = compat.video_decoder_cache()
    cache.clear()
    ds = LeRobotDataset("local/compat", root=root, video_backend="torchcodec")
    assert tuple(ds[1]["observation.images.cam"].shape) == (3, 64, 64)
    assert cache.size() >= 1, "LeRobot no longer decodes through video_utils._default_decoder_cache"
    cache.clear()
    assert cache.size() == 0


# -- EVAL_STEP_LIMIT_ATTRIBUTE -----------------------------------------------------------------------------
def test_lerobot_eval_reads_the_step_limit_attribute_our_envs_set():
    lerobot_eval = importlib.import_module("lerobot.scripts.lerobot_eval")
    source = inspect.getsource(lerobot_eval.rollout)
    assert f'env.call("{compat.EVAL_STEP_LIMIT_ATTRIBUTE}")' in source, (
        "lerobot-eval's rollout no longer reads the step limit from env._max_episode_steps; "
        "update lerobot_histat/compat.py and envs/base.py"
    )
