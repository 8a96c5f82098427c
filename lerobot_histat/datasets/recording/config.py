"""The options of ``lerobot-histat-record`` and what a run reports per task."""

# No `from __future__ import annotations`: draccus and lerobot's parser.wrap read the real field types.
from dataclasses import dataclass, field
from pathlib import Path

from lerobot.envs.configs import EnvConfig


@dataclass
class RecordConfig:
    """Options of ``lerobot-histat-record`` (LeRobot/draccus style: ``--env.type=...``)."""

    env: EnvConfig
    #: dataset id written into the metadata; nothing is pushed to the Hub
    repo_id: str = "local/histat_demos"
    #: dataset folder; default ``$HF_LEROBOT_HOME/<repo_id>``
    root: str | None = None
    #: successful episodes wanted per task (episodes already in ``root`` count)
    num_episodes: int = 50
    #: base seed: attempt ``a`` of a task uses ``seed + a``
    seed: int = 0
    #: more tasks of the same env type recorded into the same dataset after ``env.task``
    extra_tasks: list[str] = field(default_factory=list)
    #: camera frames as mp4 videos (LeRobot's default) or as PNG images inside the parquet files
    use_videos: bool = True
    #: give up on a task after this many attempts; 0 = ``3 * num_episodes + 10``
    max_attempts: int = 0
    #: finalize + reopen the dataset every N saved episodes (1 = every episode is durable)
    checkpoint_every: int = 1
    #: zero-pad ``environment_state`` to this length (0 = no padding), for tasks of different sizes
    env_state_pad_to: int = 0
    #: video codec for camera streams (LeRobot's default is libsvtav1)
    vcodec: str = "libsvtav1"
    #: when every task has its episodes, merge the one-file-per-episode checkpoints into LeRobot's usual
    #: large files (reading a dataset of many small files is slow); done in a copy, swapped in atomically
    compact: bool = True
    #: processes running expert rollouts (0 = ``os.cpu_count()``, 1 = all in this process); the main process
    #: stays the only writer and saves the episodes in seed order, so the dataset is the same for any value
    #: (for an expert that is deterministic given the seed). Never more than the episodes still needed;
    #: an expert factory that cannot be pickled (a lambda) falls back to 1 with a warning
    num_workers: int = 0
    #: standard deviation of Gaussian noise added to the *executed* arm action (every dimension but the
    #: gripper, in normalised action units); the dataset keeps the expert's clean action. DART (Laskey et al.
    #: 2017): the demonstrations then show the expert correcting small errors like a learnt policy's, states
    #: a clean expert never visits. 0 = off (the executed action is the recorded one)
    action_noise: float = 0.0
    #: steps recorded after the env first reports success, the expert going on (a place task's release and
    #: back-off). Why: the env's success comes the moment a placed cube is let go, so a place demonstration
    #: that ends there shows the gripper opening in its last frame or two, too little for a policy to learn
    #: to let go. The episode is kept only if it still succeeds at its last step. 0 = end at success
    after_success_steps: int = 0

    def __post_init__(self) -> None:
        if self.num_episodes < 0:
            raise ValueError(f"--num_episodes must be >= 0, got {self.num_episodes}")
        if self.checkpoint_every < 1:
            raise ValueError(f"--checkpoint_every must be >= 1, got {self.checkpoint_every}")
        if self.max_attempts < 0:
            raise ValueError(f"--max_attempts must be >= 0 (0 = automatic), got {self.max_attempts}")
        if self.action_noise < 0:
            raise ValueError(f"--action_noise is a standard deviation and must be >= 0, got {self.action_noise}")
        if self.after_success_steps < 0:
            raise ValueError(f"--after_success_steps must be >= 0 (0 = end at success), got {self.after_success_steps}")
        if self.num_workers < 0:
            raise ValueError(f"--num_workers must be >= 0 (0 = one per CPU core), got {self.num_workers}")
        if isinstance(self.extra_tasks, str):
            self.extra_tasks = [t.strip() for t in self.extra_tasks.strip("[]").split(",") if t.strip()]

    @property
    def tasks(self) -> list[str]:
        tasks = [self.env.task, *self.extra_tasks]
        if len(set(tasks)) != len(tasks):
            raise ValueError(f"tasks are listed twice: {tasks}; give each task once")
        return tasks

    @property
    def attempt_budget(self) -> int:
        return self.max_attempts or 3 * self.num_episodes + 10

    @property
    def root_path(self) -> Path:
        if self.root:
            return Path(self.root).expanduser()
        from lerobot.utils.constants import HF_LEROBOT_HOME

        return Path(HF_LEROBOT_HOME) / self.repo_id


@dataclass
class TaskReport:
    """What one run did for one task."""

    task: str
    description: str
    existing: int = 0
    recorded: int = 0
    attempts: int = 0
    failures: int = 0
    frames: int = 0
    seconds: float = 0.0

    @property
    def total(self) -> int:
        return self.existing + self.recorded
