"""Recording scripted-expert demonstrations into a local LeRobotDataset v3 (``lerobot-histat-record``).

Example::

    lerobot-histat-record --env.type=maniskill --env.task=PickCube-v1 \\
        --extra_tasks='[PushCube-v1]' --num_episodes=100 --seed=0 \\
        --root=outputs/demos/pick_push --repo_id=local/pick_push \\
        --env.obs_type=pixels_agent_pos --env.camera_names='[base_camera]' --use_videos=true

What it writes per frame: ``observation.state`` (env ``agent_pos``), ``observation.environment_state``,
``observation.images.<cam>`` (and ``<cam>_depth`` when the env gives depth), ``action`` (the expert's
action at that observation) and the task text (``env.task_description``), at the env's fps.

Behaviour worth knowing:

* Only successful episodes are kept; failures are discarded (their seeds are still used up). An episode
  ends at the env's first success, or ``--after_success_steps=N`` steps later (the expert going on: a
  place task's release and back-off; kept only if it still succeeds then).
* ``--num_episodes`` is the number of successful episodes wanted *per task*. Episodes already in the
  dataset count, so rerunning the same command after an interruption continues where it stopped.
* Durability: after every saved episode the dataset is finalized (parquet footers written) and
  re-opened with ``LeRobotDataset.resume``; a crash or ``kill -9`` loses at most the episode being
  recorded. On the next run, traces of an interrupted episode (unreadable trailing metadata file,
  counters in ``info.json`` that ran ahead) are repaired; the files set aside go to
  ``<root>/.interrupted/`` (nothing is deleted). While recording, each episode therefore lives in its
  own parquet/mp4 files; when a run completes every task, they are packed into LeRobot's usual large
  files by ``packing.py`` (each file read and written once; built in a copy beside the root, checked,
  swapped in by two renames; ``--compact=false`` skips it). ``--checkpoint_every=N`` trades
  durability for fewer checkpoints. LeRobot rewrites ``info.json``/``stats.json`` in place after every
  episode; while recording, those writes (and ``tasks.parquet``'s) go through a temporary file and a
  rename (``compat.atomic_metadata_writes``), so a kill mid-write cannot leave them empty.
* Seeds: attempt ``a`` of a task resets the env with ``seed + a`` and seeds the expert's rng with it;
  attempts are counted in ``<root>/meta/histat_recording.json`` (written before each attempt), so a
  resumed run never repeats a seed.
* Parallel: ``--num_workers=N`` (default 0 = one per CPU core) runs the expert rollouts in N spawned
  processes; this process alone writes the dataset, saving episodes in seed order, so the dataset does
  not depend on N (for an expert deterministic given the seed). Rollouts still in flight when a task has
  its episodes are dropped; their seeds stay used. ``--num_workers=1`` runs everything in this process.
* Several tasks: ``--extra_tasks=[...]`` (same env type and settings) or several runs into the same
  ``--root`` append episodes with new ``task_index`` values. All tasks must produce the same features;
  ``--env_state_pad_to=N`` zero-pads ``environment_state`` so tasks with different object counts fit.
* A root holding something else (another dataset's features/fps/robot, or non-dataset files) is refused
  with an error before anything is written.

One module per job:

=====================  ==================================================================================
``config.py``          the options (:class:`RecordConfig`) and the per-task result (:class:`TaskReport`)
``dataset_root.py``    what the root folder holds: refusing foreign folders and datasets, episode counts
``seeds.py``           the attempt counters (``meta/histat_recording.json``) that make seeds unique
``task_recorder.py``   one task's env + expert: per-task env configs, rollouts into frames
``parallel.py``        the worker processes running rollouts (``--num_workers``)
``writer.py``          the LeRobotDataset being written, checkpointed (finalize + resume) for durability
``repair.py``          repairing what an interrupted recording left behind
``packing.py``         writing a dataset's one-file-per-episode checkpoints as few large files, one pass
``compaction.py``      doing that to the root in place, checked and crash-safe
``recorder.py``        :func:`record_dataset`: all of the above, task by task
``cli.py``             the command line (``lerobot-histat-record``)
=====================  ==================================================================================

LeRobot internals that this relies on are reached only through :mod:`lerobot_histat.compat`.
"""

from lerobot_histat.datasets.recording.compaction import compact_dataset, compaction_paths, recover_compaction
from lerobot_histat.datasets.recording.config import RecordConfig, TaskReport
from lerobot_histat.datasets.recording.dataset_root import (
    INTERRUPTED_DIR,
    SIDECAR,
    DatasetMismatchError,
    data_file_count,
)
from lerobot_histat.datasets.recording.recorder import record_dataset
from lerobot_histat.datasets.recording.repair import recover_interrupted

__all__ = [
    "INTERRUPTED_DIR",
    "SIDECAR",
    "DatasetMismatchError",
    "RecordConfig",
    "TaskReport",
    "compact_dataset",
    "compaction_paths",
    "data_file_count",
    "record_dataset",
    "recover_compaction",
    "recover_interrupted",
]
