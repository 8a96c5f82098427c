"""The LeRobotDataset a recording writes into, checkpointed (finalize + resume) for durability."""

from __future__ import annotations

from lerobot_histat import compat
from lerobot_histat.datasets.recording.config import RecordConfig
from lerobot_histat.datasets.recording.dataset_root import inspect_root


class DatasetHandle:
    """Opens/creates the LeRobotDataset at ``cfg.root`` and checkpoints it every ``cfg.checkpoint_every``
    saved episodes: after a checkpoint everything saved so far survives a ``kill -9``."""

    def __init__(self, cfg: RecordConfig, features: dict, fps: int, robot_type: str):
        from lerobot.configs import RGBEncoderConfig
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        self.cfg = cfg
        self.root = cfg.root_path
        self.encoder = RGBEncoderConfig(vcodec=cfg.vcodec)
        state = inspect_root(self.root)
        if state == "dataset":
            self.ds = self._resume()
        else:
            if state == "empty":
                self.root.rmdir()  # LeRobot creates the folder itself and refuses an existing one
            self.ds = LeRobotDataset.create(
                cfg.repo_id, fps=fps, features=features, root=self.root, robot_type=robot_type,
                use_videos=cfg.use_videos, rgb_encoder=self.encoder,
            )
        self.since_checkpoint = 0

    def _resume(self):
        return compat.resume_dataset(self.cfg.repo_id, root=self.root, rgb_encoder=self.encoder)

    def save_episode(self) -> None:
        import datasets

        # LeRobot's metadata loading re-enables datasets' bars; one "Map" bar per episode is noise.
        datasets.disable_progress_bars()
        self.ds.save_episode()
        self.since_checkpoint += 1
        if self.since_checkpoint >= self.cfg.checkpoint_every:
            self.checkpoint()

    def checkpoint(self) -> None:
        if self.since_checkpoint == 0:
            return
        self.ds.finalize()
        self.ds = self._resume()
        self.since_checkpoint = 0

    def close(self) -> None:
        if self.ds.has_pending_frames():
            self.ds.clear_episode_buffer()
        self.ds.finalize()
