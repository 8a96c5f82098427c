"""Executing a suite plan: data once per task, then train -> evaluate -> one JSON per run.

Resumability is by files: a run whose ``runs/<run_id>.json`` exists and was evaluated on the seed range
its table asks for is done and never redone; a run without it starts again from nothing (its work folder
is removed first), so an interrupted training or evaluation never leaves a half-result behind. A run JSON
evaluated on a retired range (``test_2026``: see ``lerobot_histat.seeds``) is moved to
``runs/retired/<range>/`` and the run is evaluated again on the current range (its checkpoint when it is
still there, else trained again). Data is recorded with our experts once per task and profile; an
interrupted recording resumes (the recorder keeps every finished episode).

A run JSON (``"format": 2``) holds what a re-analysis needs: per-episode outcomes of every column
(``per_episode``: task, seed, success, length, return), the seed range's name (``eval_seed_range``), the
code's git commit and whether the tree was dirty (``git``), the training data's fingerprint
(``train_data``: episodes, frames, sha256 over ``meta/`` and ``data/``), and the train and eval commands
with paths relative to the repository (``lerobot_histat.suite.provenance``). Older JSONs lack these fields;
the report reads them all.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import time
from dataclasses import asdict
from pathlib import Path

from lerobot_histat.atomic_write import write_text_atomically
from lerobot_histat.datasets.fingerprint import dataset_fingerprint
from lerobot_histat.envs.base import EPISODE_LOG_ENV
from lerobot_histat.envs.families.cube_to_zone import CUBE_TO_ZONE
from lerobot_histat.metrics.stats import wilson_interval
from lerobot_histat.seeds import first_seed
from lerobot_histat.suite.lerobot_cli import (cli, eval_episodes, last_checkpoint, read_eval_info, run_logged,
                                              step_checkpoints)
from lerobot_histat.suite.plan import TASKS, Run
from lerobot_histat.suite.provenance import git_state, portable, portable_command, repo_path
from lerobot_histat.suite.report import seed_range_of

logger = logging.getLogger(__name__)

#: the run JSON layout this module writes (1: before per-episode outcomes, git and data fingerprints)
FORMAT = 2


def _write_json(path: Path, data: dict) -> None:
    """Atomically: a reader never sees half a file, and a crash leaves either the old file or none."""
    write_text_atomically(path, json.dumps(data, indent=1, default=str) + "\n")


def _now() -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())


class Suite:
    def __init__(self, work_dir: Path, results_dir: Path):
        # absolute, so that every recorded path can be written relative to the repository (provenance)
        self.work = Path(work_dir).resolve()
        self.results = Path(results_dir).resolve()
        self.runs_dir = self.results / "runs"
        self._actions: dict[str, dict] = {}  # task -> its normalised demonstration actions (smoothness)
        self._fingerprints: dict[Path, dict] = {}

    # -- data ----------------------------------------------------------------------------------------
    def data(self, task: str, profile) -> dict[str, Path | str]:
        """Record the task's demonstrations (and prompts for the family) unless already recorded."""
        root = self.work / "data" / task
        out: dict[str, Path | str] = {"root": root / "train", "repo_id": f"local/suite_{task}_train"}
        train_tasks = [v.task for v in CUBE_TO_ZONE.train] if TASKS[task].family else None
        jobs = [("train", out["root"], out["repo_id"], profile.demos, first_seed("demonstrations"), train_tasks)]
        if TASKS[task].family:
            out["prompt_root"], out["prompt_repo_id"] = root / "prompts", f"local/suite_{task}_prompts"
            jobs.append(("prompts", out["prompt_root"], out["prompt_repo_id"], profile.prompt_demos,
                         first_seed("prompts"), list(CUBE_TO_ZONE.variants)))
        if profile.val_demos:  # demonstrations on validation seeds: the convergence curves are scored on them
            out["val_root"], out["val_repo_id"] = root / "validation", f"local/suite_{task}_validation"
            jobs.append(("validation", out["val_root"], out["val_repo_id"], profile.val_demos,
                         first_seed("validation"), train_tasks))
        for what, dst, repo, n, seed, tasks in jobs:
            marker = dst / ".suite_recorded.json"
            if marker.is_file():
                continue
            env_args = list(TASKS[task].env_args_for(profile))  # the profile's physics pinned (sim_backend)
            if tasks:
                env_args += [f"--env.task={tasks[0]}", f"--extra_tasks=[{','.join(tasks[1:])}]"]
            if TASKS[task].family:  # e.g. the release after the success
                env_args += CUBE_TO_ZONE.record_args
            cmd = [cli("lerobot-histat-record"), *env_args, f"--num_episodes={n}", f"--root={dst}",
                   f"--repo_id={repo}", f"--seed={seed}", f"--num_workers={profile.record_workers}"]
            logger.info("recording %s %s: %d episodes%s from seed %d -> %s", task, what, n,
                        " per task" if tasks else "", seed, dst)
            wall = run_logged(cmd, root / f"record_{what}.log")
            _write_json(marker, {"command": portable_command(cmd), "wall_s": wall, "episodes_per_task": n})
        return out

    def fingerprint(self, root: Path, repo_id: str) -> dict:
        """The dataset's repo id, root (relative to the repository where inside it) and
        :func:`~lerobot_histat.datasets.fingerprint.dataset_fingerprint`, computed once per suite."""
        root = Path(root)
        if root not in self._fingerprints:
            self._fingerprints[root] = {"repo_id": repo_id, "root": portable(str(root)), **dataset_fingerprint(root)}
        return self._fingerprints[root]

    def _data_fields(self, run: Run, data: dict) -> dict:
        fields = {"train_data": self.fingerprint(data["root"], data["repo_id"])}
        if TASKS[run.task].family and run.config.uses_prompt:
            fields["prompt_data"] = self.fingerprint(data["prompt_root"], data["prompt_repo_id"])
        if run.measures_convergence:
            fields["validation_data"] = self.fingerprint(data["val_root"], data["val_repo_id"])
        return fields

    # -- one run -------------------------------------------------------------------------------------
    def result_path(self, run: Run) -> Path:
        return self.runs_dir / f"{run.run_id}.json"

    def stored(self, run: Run) -> dict | None:
        """The run's JSON as stored, or None."""
        path = self.result_path(run)
        return json.loads(path.read_text()) if path.is_file() else None

    def is_done(self, run: Run) -> bool:
        """Its JSON exists and was evaluated on the range the run asks for (not on a retired one)."""
        result = self.stored(run)
        return result is not None and seed_range_of(result) == run.eval_seeds

    def retired_path(self, run: Run, seed_range: str) -> Path:
        return self.runs_dir / "retired" / seed_range / f"{run.run_id}.json"

    def execute(self, run: Run) -> dict:
        done = self.result_path(run)
        stored = self.stored(run)
        if stored is not None:
            old_range = seed_range_of(stored)
            if old_range == run.eval_seeds:
                return stored
            # evaluated on a retired range: keep that result aside (the report no longer pools it), and
            # evaluate again on the current range
            aside = self.retired_path(run, old_range)
            aside.parent.mkdir(parents=True, exist_ok=True)
            os.replace(done, aside)
            logger.info("%s: evaluated on the retired %s range; moved to %s, evaluating on %s", run.run_id,
                        old_range, aside, run.eval_seeds)
        git = git_state()  # the code that trains and evaluates this run
        data = self.data(run.task, run.profile)
        work = self.work / "runs" / run.run_id
        p = run.profile
        twin = self._finished_twin(run)
        if twin is not None:  # e.g. a search point that is a table's setting: evaluate its checkpoint again
            ckpt = repo_path(twin["checkpoint"])
            logger.info("%s: trains as the finished %s did; evaluating its checkpoint %s", run.run_id,
                        twin["run_id"], ckpt)
            if work.exists():  # keep a checkpoint of this very run (its earlier evaluation was retired)
                for child in work.iterdir():
                    if child.resolve() not in ckpt.resolve().parents:
                        shutil.rmtree(child) if child.is_dir() else child.unlink()
            result = {**twin, "format": FORMAT, "run_id": run.run_id, "table_config": run.config.name,
                      "eval_seeds": run.eval_seeds, "eval_seed_range": run.eval_seeds,
                      "training_of": twin.get("training_of", twin["run_id"]), "git": git,
                      "train_command": portable_command(twin["train_command"]), "checkpoint": portable(str(ckpt)),
                      # the twin trained on this work dir's data (recorded once per task and profile)
                      **{k: twin.get(k) or v for k, v in self._data_fields(run, data).items()},
                      "columns": self._evaluate(run, ckpt, data, work), "finished_utc": _now()}
            _write_json(done, result)
            return result
        if work.exists():
            logger.info("%s: restarting an interrupted run from nothing", run.run_id)
            shutil.rmtree(work)
        train_cmd = [cli("lerobot-train"), *run.train_args(), f"--dataset.repo_id={data['repo_id']}",
                     f"--dataset.root={data['root']}", f"--policy.device={p.device}", "--policy.push_to_hub=false",
                     "--wandb.enable=false", f"--batch_size={p.batch_size}", f"--steps={run.steps}",
                     f"--save_freq={p.val_every if run.measures_convergence else run.steps}",
                     f"--log_freq={max(1, min(100, run.steps))}",
                     f"--num_workers={p.num_workers}", f"--output_dir={work / 'train'}", f"--seed={run.train_seed}",
                     f"--job_name=suite_{run.run_id}"]
        logger.info("%s: lerobot-train, %d steps", run.run_id, run.steps)
        train_s = run_logged(train_cmd, work / "train.log")
        ckpt = last_checkpoint(work / "train")
        if ckpt is None:
            raise RuntimeError(f"lerobot-train finished without {work / 'train/checkpoints/last/pretrained_model'}")
        curve = self._convergence(run.profile, work / "train", ckpt, data) if run.measures_convergence else None
        evals = self._evaluate(run, ckpt, data, work)
        result = {
            "format": FORMAT, "run_id": run.run_id, "table_config": run.config.name,
            "policy_type": run.config.policy_type, "tokenizer": run.config.tokenizer, "task": run.task,
            "train_seed": run.train_seed, "eval_seeds": run.eval_seeds, "eval_seed_range": run.eval_seeds,
            "git": git, **self._data_fields(run, data),
            "profile": asdict(p), "train_command": portable_command(train_cmd), "train_wall_s": train_s,
            "train_steps": run.steps, "train_s_per_1000_steps": 1000 * train_s / run.steps,
            "checkpoint": portable(str(ckpt)), "columns": evals,
            **({"validation_curve": curve} if curve is not None else {}),
            "finished_utc": _now(),
        }
        _write_json(done, result)
        if run.scores_smoothness:  # now, while the checkpoint is here: the report reads it from the JSON
            result["smoothness"] = self.smoothness(run)
        return result

    def smoothness(self, run: Run) -> dict | None:
        """Both smoothness forms of a finished run's trained tokenizer (Table IX) on 500 of the task's
        demonstration actions, stored in its run JSON the first time so that the report never needs the
        checkpoint again (checkpoints stay out of git). None when the JSON has none and the checkpoint is gone."""
        path = self.result_path(run)
        result = json.loads(path.read_text())
        if "smoothness" in result:
            return result["smoothness"]
        ckpt = repo_path(result["checkpoint"])
        if not ckpt.is_dir():
            logger.warning("%s: no smoothness in its JSON and its checkpoint %s is gone; rerun it (delete %s) "
                           "to score it", run.run_id, ckpt, path)
            return None
        from lerobot_histat.metrics.smoothness import normalised_dataset_actions, score_tokenizer
        from lerobot_histat.tokenizers.checkpoint import load_policy_tokenizer

        if run.task not in self._actions:
            data = self.data(run.task, run.profile)
            self._actions[run.task] = normalised_dataset_actions(data["root"], data["repo_id"])
        scores = score_tokenizer(load_policy_tokenizer(ckpt)[0], self._actions[run.task])
        result["smoothness"] = {**scores, "scored_utc": _now()}
        _write_json(path, result)
        return result["smoothness"]

    def _finished_twin(self, run: Run) -> dict | None:
        """The result of a finished run that trained exactly as ``run`` does and whose checkpoint is still
        there (the same training evaluated on another seed range, or this run's own earlier evaluation on a
        retired range), or None."""
        # a test run's id is its training's
        paths = [self.runs_dir / f"{i}.json" for i in (run.training_id, f"{run.training_id}__validation")
                 if i != run.run_id]
        paths += sorted(self.runs_dir.glob(f"retired/*/{run.run_id}.json"))
        for path in paths:
            if path.is_file():
                other = json.loads(path.read_text())
                if repo_path(other["checkpoint"]).is_dir():
                    return other
        return None

    def _convergence(self, p, train_dir: Path, last: Path, data: dict) -> list[dict]:
        """Action L1 on the validation demonstrations at every kept checkpoint, then only the last one is kept."""
        from lerobot_histat.metrics.validation_loss import validation_l1

        curve = []
        for step, model in step_checkpoints(train_dir):
            v = validation_l1(model, data["val_root"], data["val_repo_id"], batches=p.val_batches,
                              batch_size=p.batch_size, device=p.device)
            curve.append({"step": step, **v})
            logger.info("validation action L1 at step %d: %.4f (%d frames)", step, v["l1"], v["frames"])
        for step, model in step_checkpoints(train_dir):
            if model.parent.resolve() != last.parent.resolve():
                shutil.rmtree(model.parent)  # the curve is written; the runs keep their last checkpoint only
        return curve

    def _evaluate(self, run: Run, ckpt: Path, data: dict, work: Path) -> dict[str, dict]:
        p, env_args = run.profile, list(TASKS[run.task].env_args_for(run.profile))  # as the data was recorded
        base = [cli("lerobot-eval"), f"--policy.path={ckpt}", f"--policy.device={p.device}"]
        if not TASKS[run.task].family:
            first = first_seed(run.eval_seeds)
            return {"task": self._eval_cell(base + env_args, [(None, first)], p.eval_episodes, p, work / "eval")}
        prompt = ([f"--policy.prompt_dataset_root={data['prompt_root']}",
                   f"--policy.prompt_dataset_repo_id={data['prompt_repo_id']}"] if run.config.uses_prompt else [])
        columns = {}
        for column, pairs, held_out in (("trained pairs", CUBE_TO_ZONE.train, False),
                                        ("held-out pairs", CUBE_TO_ZONE.held_out, True)):
            per_pair = math.ceil(p.eval_episodes / len(pairs))
            cells = [(v.task, CUBE_TO_ZONE.rollout_seeds(run.eval_seeds, held_out, k, 1)[0])
                     for k, v in enumerate(pairs)]
            columns[column] = self._eval_cell(base + env_args + prompt, cells, per_pair, p,
                                              work / f"eval_{column.split()[0]}")
        return columns

    def _eval_cell(self, base: list[str], cells: list, n: int, p, out: Path) -> dict:
        """One column: ``lerobot-eval`` per (task, first seed) of ``cells``, ``n`` episodes each, pooled; with
        every episode's outcome (``per_episode``) and the commands as run (paths relative to the repo)."""
        successes = episodes = 0
        eval_s, commands, per_episode = 0.0, [], []
        for task, seed in cells:
            folder = out / (task or "task")
            log = folder.parent / f"{folder.name}.episodes.jsonl"  # the envs' per-episode lines (lengths)
            log.unlink(missing_ok=True)
            cmd = [*base, *([f"--env.task={task}"] if task else []), f"--eval.n_episodes={n}",
                   f"--eval.batch_size={min(p.eval_batch_size, n)}", f"--output_dir={folder}", f"--seed={seed}"]
            run_logged(cmd, folder.with_suffix(".log"), extra_env={EPISODE_LOG_ENV: str(log)})
            r = read_eval_info(folder)
            eps = eval_episodes(folder, seed, log, task, info=r)
            successes, episodes, eval_s = successes + r.successes, episodes + r.episodes, eval_s + r.eval_seconds
            commands.append(portable_command(cmd))
            per_episode += eps
        lo, hi = wilson_interval(successes, episodes)
        return {"successes": successes, "episodes": episodes, "rate": successes / episodes, "wilson95": [lo, hi],
                "eval_s": eval_s, "commands": commands, "per_episode": per_episode}
