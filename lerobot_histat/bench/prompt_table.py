"""What the in-context tables (``benchmarks/icl_table.py``, ``benchmarks/icl_stack_table.py``) share, whatever
family they measure: the command line, loading the checkpoints and the prompt demonstrations, the resumable
per-cell files, the fingerprints of the data a figure came from, and writing the result.

A table is rows (a policy or a reference, e.g. the right prompt, BC, replay) by columns (trained / held-out
variants); each cell's per-episode outcomes go to ``<work_dir>/<row>_<column>[_full_length].json`` as soon as
they are measured, and a cell whose file exists is read back instead of rerun (delete it to measure again),
unless it was measured with other weights, seeds or episode count (``cell_meta``): then it is refused.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

from lerobot_histat.atomic_write import write_text_atomically
from lerobot_histat.bench.machine import machine_info

logger = logging.getLogger(__name__)

__all__ = ["add_table_arguments", "cell_meta", "cell_path", "checkpoint_id", "data_fingerprints", "fmt_share",
           "load_models", "measure_cells", "missing_prompts", "oracle_on_held_out", "prompt_actions_by_task",
           "read_or_measure_cell", "result_header", "row_checkpoint", "run_table", "split_list", "write_result"]


def add_table_arguments(p: argparse.ArgumentParser, *, rows: str, work_dir: str, out: str, prompt_help: str,
                        full_length_help: str) -> argparse.ArgumentParser:
    """The options every in-context table takes (each table gives its own defaults and help texts)."""
    p.add_argument("--checkpoint", help="icrt_histat checkpoint (pretrained_model folder)")
    p.add_argument("--bc_checkpoint", help="icrt_histat checkpoint trained with --policy.use_prompt=false")
    p.add_argument("--oracle_checkpoint", help="checkpoint trained on data recorded with --env.task_in_state=true")
    p.add_argument("--prompt_root", required=True, help=prompt_help)
    p.add_argument("--prompt_repo_id", default="local/icl_prompts")
    p.add_argument("--rows", default=rows)
    p.add_argument("--columns", default="trained,held_out",
                   help="which columns to measure now (two processes can share a --work_dir, one column each)")
    p.add_argument("--episodes", type=int, default=50, help="episodes per cell (at least)")
    p.add_argument("--seeds", choices=("test", "validation"), default="test")
    p.add_argument("--batch_size", type=int, default=10)
    p.add_argument("--full_length", action="store_true", help=full_length_help)
    p.add_argument("--snap_binary_actions", action="store_true",
                   help="snap the checkpoints' two-valued action dimensions (the gripper) to their two values "
                        "(policies/binary_actions.py), also for checkpoints trained without "
                        "--policy.snap_binary_actions")
    p.add_argument("--work_dir", default=work_dir)
    p.add_argument("--out", default=out)
    return p


def split_list(text: str) -> list[str]:
    """``"a, b,,c"`` -> ``["a", "b", "c"]`` (``--rows``, ``--columns``)."""
    return [x.strip() for x in text.split(",") if x.strip()]


def cell_path(work: Path, row: str, column: str, full_length: bool) -> Path:
    """Where a cell's outcomes are kept (full-length cells apart, so neither resumes from the other)."""
    return Path(work) / f"{row}_{column}{'_full_length' if full_length else ''}.json"


#: cell-file keys added after files were first written, and what a file without one was measured with
META_DEFAULTS = {"snap_binary_actions": False}


def read_or_measure_cell(path: Path, outcome_type: type, measure: Callable[[], list],
                         meta: dict | None = None) -> tuple[list, float | None]:
    """``(outcomes, seconds)``: the cell file's outcomes (``outcome_type(**episode)``; seconds None: nothing
    measured now) if ``path`` exists, else ``measure()``'s, written to ``path`` (atomically, so that a killed
    run leaves no half file to resume from) with the seconds they took and ``meta`` (e.g. the seeds' range,
    the checkpoint). A file whose stored ``meta`` differs from this run's in a key both have (another
    checkpoint, seeds' range or episode count) is refused, so that a reused ``--work_dir`` never passes old
    numbers off as this run's."""
    path = Path(path)
    if path.exists():
        stored = json.loads(path.read_text())
        # a key a file from before it was kept lacks reads as its default (META_DEFAULTS), else is not compared
        old = {k: stored.get(k, META_DEFAULTS.get(k)) for k in (meta or {}) if k in stored or k in META_DEFAULTS}
        clash = {k: (old[k], v) for k, v in (meta or {}).items() if k in old and old[k] != v}
        if clash:
            then = ", ".join(f"{k}={old!r}" for k, (old, _) in clash.items())
            now = ", ".join(f"{k}={new!r}" for k, (_, new) in clash.items())
            raise SystemExit(f"{path} was measured with {then}, not this run's {now}; delete it to measure the "
                             f"cell again, or give another --work_dir")
        return [outcome_type(**o) for o in stored["episodes"]], None
    t0 = time.perf_counter()
    outcomes = measure()
    seconds = time.perf_counter() - t0
    write_text_atomically(path, json.dumps({"episodes": [dataclasses.asdict(o) for o in outcomes],
                                            "seconds": seconds, **(meta or {})}, indent=0))
    return outcomes, seconds


def checkpoint_id(path: str | None) -> dict | None:
    """Which weights a cell was measured with: the checkpoint folder it really is (``last`` resolved to its
    step; relative to the working directory when below it) and a hash of its ``model.safetensors``, so that
    retraining into the same folder is told apart too."""
    if not path:
        return None
    real = Path(path).resolve()
    weights = real / "model.safetensors"
    digest = hashlib.sha256(weights.read_bytes()).hexdigest()[:16] if weights.is_file() else None
    try:
        shown = str(real.relative_to(Path.cwd().resolve()))
    except ValueError:
        shown = str(real)
    return {"path": shown, "model_sha256_16": digest}


def measure_cells(rows: Iterable[str], columns: Iterable[str], *, work: Path, full_length: bool,
                  measure_now: Iterable[str], measure: Callable[[str, str], list], outcome_type: type,
                  summarise: Callable[[list], dict], meta: dict | Callable[[str], dict] | None = None,
                  skip: Callable[[str, str], bool] = lambda row, column: False,
                  report: Callable[[str, str, dict, list], str] | None = None) -> tuple[dict, dict]:
    """``(cells, seconds)``: each ``(row, column)`` cell's ``summarise(outcomes)``, keyed ``<row>_<column>``,
    and the seconds of the cells measured now. A cell is read back from its file when it has one; otherwise
    it is measured (``measure(row, column)``) only if its column is in ``measure_now``, and left out if not.
    ``skip``: cells that do not exist (e.g. the oracle on held-out variants); ``report``: a line to print per
    cell; ``meta``: kept in each cell's file and checked on read-back (a dict, or ``meta(row)``)."""
    measure_now = set(measure_now)
    cells, timing = {}, {}
    for row in rows:
        for col in columns:
            if skip(row, col):
                continue
            path = cell_path(work, row, col, full_length)
            if not path.exists() and col not in measure_now:
                continue
            outcomes, seconds = read_or_measure_cell(path, outcome_type, lambda r=row, c=col: measure(r, c),
                                                     meta(row) if callable(meta) else meta)
            if seconds is not None:
                timing[f"{row}_{col}"] = seconds
            cells[f"{row}_{col}"] = s = summarise(outcomes)
            if report is not None:
                print(report(row, col, s, outcomes), flush=True)
    return cells, timing


def load_models(a, load: Callable, prompt_ds) -> dict:
    """The table's policies, ``name -> (policy, preprocessor, postprocessor)`` (``load``: e.g.
    ``lerobot_histat.bench.loading.load_for_eval``): ``icrt`` from ``--checkpoint``, prompted with every
    demonstration of the prompt dataset ``prompt_ds`` (other layouts than any rollout's), one drawn at random
    per env; ``bc`` and ``oracle`` from theirs. A checkpoint not given is left out."""
    models: dict = {}
    if a.checkpoint:
        models["icrt"] = load(a.checkpoint)
        models["icrt"][0].use_prompts(prompt_ds, episodes=list(range(prompt_ds.meta.total_episodes)))
        models["icrt"][0].config.prompt_sampling = "random"
    if a.bc_checkpoint:
        models["bc"] = load(a.bc_checkpoint)
    if a.oracle_checkpoint:
        models["oracle"] = load(a.oracle_checkpoint)
    if getattr(a, "snap_binary_actions", False):
        from lerobot_histat.policies.binary_actions import add_binary_action_snap

        for name, (_policy, _pre, post) in models.items():
            step = add_binary_action_snap(post)
            logger.info("%s: snapping action dimensions %s to their two values", name, step.dims or "none")
    return models


def prompt_actions_by_task(repo_id: str, root: str, task_of: Callable[[str], str]) -> tuple[object, dict]:
    """The prompt dataset and its episodes' actions per task id (for the replay row); ``task_of``: an
    episode's task text -> its task id (the family's ``by_description(text).task``)."""
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id, root=root)
    eps = ds.meta.episodes.with_format("numpy")
    actions = np.asarray(ds.hf_dataset.with_format("numpy")["action"], dtype=np.float32)
    by_task: dict[str, list] = {}
    for tasks, start, end in zip(eps["tasks"], eps["dataset_from_index"], eps["dataset_to_index"], strict=True):
        by_task.setdefault(task_of(str(tasks[0])), []).append(actions[start:end])
    return ds, by_task


def data_fingerprints(a) -> dict:
    """Fingerprints of the prompt dataset and of each checkpoint's training dataset (from its
    ``train_config.json``), so that a later analysis knows which data a figure came from."""
    from lerobot_histat.datasets.fingerprint import dataset_fingerprint

    roots = {"prompts": a.prompt_root}
    for name, ckpt in (("icrt", a.checkpoint), ("bc", a.bc_checkpoint), ("oracle", a.oracle_checkpoint)):
        cfg = Path(ckpt or "") / "train_config.json"
        if ckpt and cfg.is_file():
            roots[f"{name}_training"] = (json.loads(cfg.read_text()).get("dataset") or {}).get("root")
    out = {}
    for name, root in roots.items():
        try:
            out[name] = {"root": root, **dataset_fingerprint(root)} if root else None
        except FileNotFoundError as e:
            out[name] = {"root": root, "error": str(e)}
    return out


def fmt_share(s: dict, key: str) -> str:
    """``"k/n = r% (lo-hi%)"`` of the summary ``s``'s entry ``key`` (its own ``n``, else the cell's)."""
    r = s[key]
    n = r.get("n", s["n"])
    return f"{r['k']}/{n} = {100 * r['rate']:.0f}% ({100 * r['ci95'][0]:.0f}-{100 * r['ci95'][1]:.0f}%)"


def markdown_table(cells: dict, rows: dict[str, str], columns: Iterable[str], headers: tuple[str, str],
                   cell: Callable[[str, dict], str]) -> str:
    """The markdown table of a prompt table: a line per row (``rows``: name -> label), a column per
    ``columns``, ``cell(row, summary)`` for each measured cell (``cells["<row>_<column>"]``), "not run" else."""
    lines = [f"| row | {' | '.join(headers)} |", "|---" * (1 + len(headers)) + "|"]
    for row, label in rows.items():
        vals = [cell(row, cells[f"{row}_{col}"]) if f"{row}_{col}" in cells else "not run" for col in columns]
        lines.append(f"| {label} | {' | '.join(vals)} |")
    return "\n".join(lines)


def result_header(script: str, argv: list[str] | None, a, fingerprints: Callable = data_fingerprints) -> dict:
    """The fields every table's JSON starts with: the command (relative to the repository), the machine (with
    the git commit), the data fingerprints, the seeds' range, full length or not, and the checkpoints."""
    return {
        "command": f"python {script} " + " ".join(sys.argv[1:] if argv is None else argv),
        "machine": machine_info(),  # with the git commit
        "data": fingerprints(a),
        "seeds": a.seeds, "full_length": a.full_length,
        "snap_binary_actions": bool(getattr(a, "snap_binary_actions", False)),
        "checkpoints": {"icrt": a.checkpoint, "bc": a.bc_checkpoint, "oracle": a.oracle_checkpoint},
        "prompt_root": a.prompt_root,
    }


def write_result(out: str | Path, result: dict, table: str) -> Path:
    """``result`` as JSON to ``out`` and the markdown ``table`` to ``out`` with ``.md``; returns ``out``."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    out.with_suffix(".md").write_text(table + "\n")
    print(f"\nwrote {out} and {out.with_suffix('.md')}")
    return out


def missing_prompts(rows: Iterable[str], columns: Iterable[str], column_variants: dict, rows_with_prompts:
                    Iterable[str], prompt_actions: dict) -> list[str]:
    """Variants of the columns measured now that a row needs a prompt demonstration of (``rows_with_prompts``:
    the prompted rows and the replay) and the prompt dataset lacks."""
    if not set(rows) & set(rows_with_prompts):
        return []
    return [v.task for c in columns for v in column_variants[c] if v.task not in prompt_actions]


#: rows measured with a checkpoint of their own (the prompted rows use ``--checkpoint``)
OWN_CHECKPOINT_ROWS = {"bc": "bc_checkpoint", "oracle": "oracle_checkpoint"}


def row_checkpoint(a, row: str, prompted_rows: Sequence[str]) -> str | None:
    """The checkpoint a row is measured with (None: not given, or a row without one, e.g. the replay)."""
    if row in prompted_rows:
        return a.checkpoint
    return getattr(a, OWN_CHECKPOINT_ROWS[row]) if row in OWN_CHECKPOINT_ROWS else None


def cell_meta(a, row: str, prompted_rows: Sequence[str]) -> dict:
    """What a cell's outcomes depend on besides its row and column, kept in its file and checked when it is
    read back: full length or not, the seeds' range, the episode count, the row's checkpoint and whether its
    binary actions were snapped."""
    return {"full_length": a.full_length, "seeds": a.seeds, "episodes_per_cell": a.episodes,
            "checkpoint": checkpoint_id(row_checkpoint(a, row, prompted_rows)),
            "snap_binary_actions": bool(getattr(a, "snap_binary_actions", False))}


def oracle_on_held_out(row: str, column: str) -> bool:
    """The cells no table has: the oracle is trained with the trained variants' ids only, so it has none for
    a held-out variant."""
    return row == "oracle" and column == "held_out"


def run_table(a, argv: list[str] | None, *, script: str, rows: dict[str, str], columns: dict,
              prompted_rows: Sequence[str], prompt_demos: Callable, measure: Callable, load: Callable,
              outcome_type: type, summarise: Callable[[list], dict], markdown: Callable[[dict, object], str],
              report: Callable[[str, str, dict, list], str], split: dict,
              skip: Callable[[str, str], bool] | None = None) -> int:
    """A prompt table's whole run, the same for every family: check ``--rows`` and ``--columns``, drop the
    rows whose checkpoint was not given, refuse before anything runs if a cell to measure needs a prompt the
    dataset lacks, measure (or read back) every cell, print the markdown and write the result.

    ``rows``: name -> label; ``columns``: name -> the family's variants; ``prompt_demos(a)``: the prompt
    dataset and its actions per task; ``measure(row, column, a, models, prompt_actions)``: a cell's outcomes;
    ``split``: the family's train / held-out variants, kept in the result; ``skip``: cells that do not exist
    (default ``oracle_on_held_out``)."""
    skip = skip or oracle_on_held_out
    work = Path(a.work_dir)
    wanted = split_list(a.rows)
    unknown = [r for r in wanted if r not in rows]
    if unknown:
        raise SystemExit(f"unknown rows {unknown}; choose from {list(rows)}")
    needs_one = (*prompted_rows, *OWN_CHECKPOINT_ROWS)
    wanted = [r for r in wanted if r not in needs_one or row_checkpoint(a, r, prompted_rows)]
    measure_now = split_list(a.columns)
    unknown = [c for c in measure_now if c not in columns]
    if unknown:
        raise SystemExit(f"unknown columns {unknown}; choose from {list(columns)}")
    prompt_ds, prompt_actions = prompt_demos(a)
    # only the cells to measure now need prompts (a cell with a file is read back)
    to_measure = [c for c in measure_now
                  if any(not skip(r, c) and not cell_path(work, r, c, a.full_length).exists() for r in wanted)]
    missing = missing_prompts(wanted, to_measure, columns, (*prompted_rows, "replay"), prompt_actions)
    if missing:
        raise SystemExit(f"the prompt dataset {a.prompt_root} has no demonstration of {missing}; record them "
                         f"(lerobot-histat-record --extra_tasks=...) or leave those columns out (--columns)")
    work.mkdir(parents=True, exist_ok=True)
    models = load_models(a, load, prompt_ds)
    metas = {r: cell_meta(a, r, prompted_rows) for r in wanted}  # once a row: it hashes the row's weights
    cells, timing = measure_cells(
        wanted, columns, work=work, full_length=a.full_length, measure_now=measure_now,
        measure=lambda row, col: measure(row, col, a, models, prompt_actions), outcome_type=outcome_type,
        summarise=summarise, meta=metas.__getitem__, skip=skip, report=report)
    table = markdown(cells, a)
    print("\n" + table)
    result = {**result_header(script, argv, a), "split": split, "cells": cells, "seconds_measured_now": timing,
              "markdown": table}
    write_result(a.out, result, table)
    return 0
