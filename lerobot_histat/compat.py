"""The one seam between lerobot-histat and LeRobot's internals.

Everything here leans on something LeRobot does not promise: a private name, the import binding a
LeRobot module reads a function through, or the workaround of a LeRobot bug. It was written for
lerobot 0.6.x (tested with 0.6.1). ``tests/test_compat.py`` exercises each piece against the installed
LeRobot, so a release that changes one of them fails there, and at run time the error names the LeRobot
version, the missing name and the fix.

=====================================  ==========================================================
piece                                  what it relies on (used by)
=====================================  ==========================================================
:func:`resume_dataset`                 ``lerobot.datasets.dataset_metadata.load_episodes``, the
                                       binding ``LeRobotDatasetMetadata`` loads episodes through
                                       (recorder checkpoints, ``datasets/recording/writer.py``)
:func:`video_decoder_cache`            ``lerobot.datasets.video_utils._default_decoder_cache``
                                       (cleared after compaction, ``recording/compaction.py``)
:data:`EVAL_STEP_LIMIT_ATTRIBUTE`      ``lerobot-eval``'s rollout reads ``env._max_episode_steps``
                                       from each env (our env types set it, ``envs/base.py``)
:func:`atomic_metadata_writes`        ``lerobot.datasets.io_utils.write_json`` and
                                       ``lerobot.datasets.dataset_metadata.write_tasks``, the
                                       bindings LeRobot writes ``info.json``/``stats.json`` and
                                       ``tasks.parquet`` through (``recording/recorder.py``)
=====================================  ==========================================================
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import itertools
import json
import re
import importlib.metadata
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from packaging.version import InvalidVersion, Version

from lerobot_histat.atomic_write import replace_atomically

#: The LeRobot release series this module was written for, and the release it was tested with.
SUPPORTED_SERIES = (0, 6)
TESTED_VERSION = "0.6.1"
#: The attribute lerobot-eval's ``rollout`` reads the step limit from (``env.call(...)``).
EVAL_STEP_LIMIT_ATTRIBUTE = "_max_episode_steps"

_FIX = (
    f"Install the LeRobot release lerobot-histat was tested with: `pip install 'lerobot=={TESTED_VERSION}'` "
    "(or `pip install -c constraints.txt -e .` in a checkout), or report this message to the lerobot-histat "
    "maintainers so that lerobot_histat/compat.py can be updated."
)


class LeRobotCompatError(RuntimeError):
    """The installed LeRobot lacks an internal that lerobot-histat relies on."""


class LeRobotVersionWarning(UserWarning):
    """The installed LeRobot is outside the release series lerobot-histat was written for."""


# -- the version guard ------------------------------------------------------------------------------------
def installed_lerobot_version() -> str:
    try:
        return importlib.metadata.version("lerobot")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def is_supported_version(version: str) -> bool:
    try:
        return Version(version).release[:2] == SUPPORTED_SERIES
    except InvalidVersion:
        return False


def version_problem(version: str | None = None) -> str | None:
    """What is wrong with LeRobot ``version`` (default: the installed one); None when it is supported."""
    version = installed_lerobot_version() if version is None else version
    if is_supported_version(version):
        return None
    series = ".".join(map(str, SUPPORTED_SERIES))
    return (
        f"lerobot {version} is installed, but lerobot-histat was written for lerobot {series}.x and uses "
        f"some of its internals (lerobot_histat/compat.py). {_FIX}"
    )


def missing_internal_error(name: str, version: str | None = None) -> LeRobotCompatError:
    """The error for a LeRobot internal ``name`` that is not there (or no longer behaves as expected)."""
    version = installed_lerobot_version() if version is None else version
    series = ".".join(map(str, SUPPORTED_SERIES))
    return LeRobotCompatError(
        f"lerobot {version} has no {name}, which lerobot-histat relies on (written for lerobot {series}.x, "
        f"tested with {TESTED_VERSION}). {_FIX}"
    )


def require(module_name: str, attribute: str) -> Any:
    """``module_name.attribute`` of LeRobot, or :class:`LeRobotCompatError` naming what is missing."""
    try:
        module = importlib.import_module(module_name)
    except ImportError:
        raise missing_internal_error(f"module {module_name}") from None
    try:
        return getattr(module, attribute)
    except AttributeError:
        raise missing_internal_error(f"{module_name}.{attribute}") from None


def warn_if_unsupported_version() -> None:
    problem = version_problem()
    if problem is not None:
        warnings.warn(problem, LeRobotVersionWarning, stacklevel=2)


warn_if_unsupported_version()


# -- resuming a dataset quickly -----------------------------------------------------------------------------
#: parquet file -> ((size, mtime_ns), its table without stats/* columns); unchanged files are read once.
_EPISODE_TABLES: dict[str, tuple[tuple[int, int], Any]] = {}


def read_episode_metadata(local_dir: Path):
    """Drop-in for ``lerobot.datasets.io_utils.load_episodes``: the same rows and columns (no ``stats/*``)
    as an in-memory ``datasets.Dataset``, reading each unchanged file once per process."""
    import datasets
    import pyarrow as pa
    import pyarrow.parquet as pq
    from datasets.table import InMemoryTable

    paths = sorted((Path(local_dir) / "meta" / "episodes").glob("*/*.parquet"))
    if not paths:
        raise FileNotFoundError(f"no episode metadata under {local_dir}/meta/episodes")
    tables = []
    digest = hashlib.sha256()
    for path in paths:
        st = path.stat()
        key = (st.st_size, st.st_mtime_ns)
        digest.update(f"{path}:{key}".encode())
        hit = _EPISODE_TABLES.get(str(path))
        if hit is None or hit[0] != key:
            table = pq.read_table(path)
            table = table.select([c for c in table.column_names if not c.startswith("stats/")])
            hit = _EPISODE_TABLES[str(path)] = (key, table)
        tables.append(hit[1])
    table = pa.concat_tables(tables, promote_options="default").combine_chunks()
    # An explicit fingerprint: without one `datasets` pickles the whole table to hash it (seconds).
    return datasets.Dataset(InMemoryTable(table), fingerprint=digest.hexdigest()[:32])


@contextlib.contextmanager
def _attribute_replaced(owner: Any, name: str, value: Any) -> Iterator[None]:
    original = getattr(owner, name)
    setattr(owner, name, value)
    try:
        yield
    finally:
        setattr(owner, name, original)


def resume_dataset(repo_id: str, root: Path, **resume_kwargs):
    """``LeRobotDataset.resume(repo_id, root=root, ...)``, with episode metadata read by
    :func:`read_episode_metadata`.

    Why: LeRobot's resume reloads all episode metadata through ``datasets.Dataset.from_parquet``, which
    builds an on-disk cache each time: seconds per call with a few hundred one-episode files, i.e.
    quadratic over a recording that checkpoints every episode. The same rows read with pyarrow take
    milliseconds. LeRobot offers no hook, so the function is swapped where ``LeRobotDatasetMetadata``
    looks it up (``lerobot.datasets.dataset_metadata.load_episodes``) for the duration of the call.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    metadata_module = importlib.import_module("lerobot.datasets.dataset_metadata")
    require("lerobot.datasets.dataset_metadata", "load_episodes")
    with _attribute_replaced(metadata_module, "load_episodes", read_episode_metadata):
        return LeRobotDataset.resume(repo_id, root=root, **resume_kwargs)


# -- crash-safe metadata writes -------------------------------------------------------------------------------
def write_json_atomically(data: Any, fpath: Path) -> None:
    """Drop-in for ``lerobot.utils.io_utils.write_json`` (same content and format), written atomically."""

    def write(tmp: Path) -> None:
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(data, f, indent=4, ensure_ascii=False)

    replace_atomically(fpath, write)


def write_tasks_atomically(tasks, local_dir: Path) -> None:
    """Drop-in for ``lerobot.datasets.io_utils.write_tasks``, written atomically."""
    path = Path(local_dir) / require("lerobot.datasets.utils", "DEFAULT_TASKS_PATH")
    replace_atomically(path, tasks.to_parquet)


@contextlib.contextmanager
def atomic_metadata_writes() -> Iterator[None]:
    """While active, LeRobot writes ``meta/info.json``, ``meta/stats.json`` and ``meta/tasks.parquet``
    atomically.

    Why: LeRobot rewrites ``info.json`` and ``stats.json`` after every saved episode by truncating and
    rewriting them in place, so a ``kill -9`` during that write leaves an empty ``info.json`` and a dataset
    nothing can open (seen in CI: the recorder's kill test). Swapped where LeRobot looks them up:
    ``write_info``/``write_stats`` read ``write_json`` from ``lerobot.datasets.io_utils``, and
    ``LeRobotDatasetMetadata`` reads ``write_tasks`` from ``lerobot.datasets.dataset_metadata``.
    """
    io_utils = importlib.import_module("lerobot.datasets.io_utils")
    metadata_module = importlib.import_module("lerobot.datasets.dataset_metadata")
    require("lerobot.datasets.io_utils", "write_json")
    require("lerobot.datasets.dataset_metadata", "write_tasks")
    with _attribute_replaced(io_utils, "write_json", write_json_atomically), \
            _attribute_replaced(metadata_module, "write_tasks", write_tasks_atomically):
        yield


# -- LeRobotDataset v3's file layout ---------------------------------------------------------------------------
#: kind -> the name of LeRobot's path template (``lerobot.datasets.utils``)
_LAYOUT = {"data": "DEFAULT_DATA_PATH", "episodes": "DEFAULT_EPISODES_PATH", "video": "DEFAULT_VIDEO_PATH"}


def v3_path(kind: str, chunk_index: int, file_index: int, **fields: Any) -> str:
    """The relative path LeRobot gives a ``kind`` file ("data", "episodes", "video" with ``video_key``)."""
    return require("lerobot.datasets.utils", _LAYOUT[kind]).format(chunk_index=chunk_index, file_index=file_index,
                                                                   **fields)


def v3_glob(kind: str, **fields: Any) -> str:
    """A glob (relative to the dataset root) matching every ``kind`` file: the template, indices as ``*``."""
    template = require("lerobot.datasets.utils", _LAYOUT[kind])
    return re.sub(r"\{(chunk|file)_index[^}]*\}", "*", template).format(**fields)


def v3_dir(kind: str, **fields: Any) -> str:
    """The folder (relative to the dataset root) that holds every ``kind`` file, e.g. ``meta/episodes``."""
    parts = v3_glob(kind, **fields).split("/")
    return "/".join(itertools.takewhile(lambda part: "*" not in part, parts))


def v3_indices(path: Path) -> tuple[int, int]:
    """``(chunk_index, file_index)`` of a file named by the layout (``.../chunk-003/file-012.parquet``)."""
    m = re.search(r"chunk-(\d+)/file-(\d+)\.\w+$", Path(path).as_posix())
    if m is None:
        raise missing_internal_error(f"LeRobot's chunk-NNN/file-NNN naming (got {path})")
    return int(m.group(1)), int(m.group(2))


# -- lerobot-train's log line ------------------------------------------------------------------------------
# LeRobot writes no per-step timing to a file (only its log: MetricsTracker.__str__), e.g.
# "step:40 smpl:640 ep:3 epch:0.31 loss:0.512 grdn:1.2 lr:1.0e-04 updt_s:0.081 data_s:0.002 smp/s:198";
# each value is the mean (updt_s/data_s: max) over the log window; counts are format_big_number'd (1K, 2M).
_TRAIN_LOG = re.compile(r"step:(\d+(?:\.\d+)?)([KMBTQ]?) smpl:\S+ .*?updt_s:([\d.]+) data_s:([\d.]+)")
_BIG = {"": 1, "K": 10**3, "M": 10**6, "B": 10**9, "T": 10**12, "Q": 10**15}


def train_log_windows(text: str) -> list[dict]:
    """``lerobot-train``'s log windows in order: ``{"step", "updt_s", "data_s"}`` (tqdm's bar shares the log,
    separated by carriage returns)."""
    windows = []
    for line in re.split(r"[\r\n]", text):
        m = _TRAIN_LOG.search(line)
        if m:
            windows.append({"step": round(float(m.group(1)) * _BIG[m.group(2)]),
                            "updt_s": float(m.group(3)), "data_s": float(m.group(4))})
    return windows


# -- ACT's latent input ------------------------------------------------------------------------------------
def act_latent_input_layer(act_model):
    """The layer through which LeRobot's ``ACT.forward`` feeds its latent (zeros without the cVAE) into the
    transformer encoder: act_histat hands the tokenizer latent in there (a forward pre-hook; the policy also
    checks, on every call, that ACT really ran it)."""
    layer = getattr(act_model, "encoder_latent_input_proj", None)
    if not isinstance(layer, importlib.import_module("torch.nn").Module):
        raise missing_internal_error("lerobot.policies.act.modeling_act.ACT.encoder_latent_input_proj (a layer)")
    return layer


# -- the video decoder cache -------------------------------------------------------------------------------
def video_decoder_cache():
    """LeRobot's process-wide video decoder cache (keyed by video path), which must be cleared when the
    files at those paths are replaced (compaction): it would keep decoding the old videos."""
    cache = require("lerobot.datasets.video_utils", "_default_decoder_cache")
    if not callable(getattr(cache, "clear", None)):
        raise missing_internal_error("lerobot.datasets.video_utils._default_decoder_cache.clear()")
    return cache


