"""The rollout plumbing the in-context measurements share, for any family whose variants observe alike.

A family's scoring module (``prompt_following``: the first (cube, zone) pair placed; ``stage_following``: the
stages of a tower order) says what to keep of each step's ``info`` (``record``) and when an episode has
reached what it is judged by (``reached``); the loops here run the episodes and hand back, per episode, the
list of what was kept at every step run:

* :func:`rollout_records`: a policy closed-loop, as lerobot-eval runs it (``lerobot.scripts.lerobot_eval``:
  LeRobot's observation conversion, the env's task text, the policy's own processors, ``select_action`` once
  per step), prompted by a task text of the caller's choice;
* :func:`replay_records`: a prompt demonstration's actions open-loop on a new layout (the floor);
* :func:`independent_rollout_seeds` and :func:`other_variant`: the seeds and the other variant of a row that
  must be evidence independent of the right-prompt row's.

The envs always run past the simulator's success (``terminate_on_success=False``, :func:`run_past_success`):
the loops stop a batch themselves once every episode in it has ``reached``, or, with ``full_length``, only at
the env's step limit. An episode that reached is still stepped while others of its batch run on (as before
this module was factored out), so a scoring module reads a stopped episode's records up to its own stop.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import numpy as np
import torch

from lerobot_histat.metrics.stats import wilson
from lerobot_histat.seeds import seeds as range_seeds

__all__ = ["INDEPENDENT_OFFSET", "ROLLOUT_RANGES", "SEEDS_PER_PAIR", "independent_rollout_seeds", "other_variant",
           "replay_records", "rollout_records", "run_past_success", "share"]

#: :func:`independent_rollout_seeds`: offset into each column's block of its range (the trained variants'
#: block starts at 0, the held-out variants' at 50000, as in the families' ``rollout_seeds``), and seeds per
#: variant at most
INDEPENDENT_OFFSET = 20_000
SEEDS_PER_PAIR = 1_000
#: the ranges rollouts may use (choices on validation, reported figures on test)
ROLLOUT_RANGES = ("validation", "test")


def run_past_success(env_cfg, task: str):
    """The env config for ``task``, running past success (the loops stop episodes themselves)."""
    return dataclasses.replace(env_cfg, task=task, terminate_on_success=False, features={}, features_map={})


def rollout_records(policy, preprocessor, postprocessor, env_cfg, env_task: str, seeds: Sequence[int], *,
                    record: Callable[[dict], object], reached: Callable[[object], bool],
                    prompt_text: str | None = None, batch_size: int = 10, full_length: bool = False,
                    prompt_seed: int | None = None,
                    record_step: Callable[[object, np.ndarray, dict], object] | None = None) -> list[list]:
    """Roll ``policy`` out on ``env_task`` from ``seeds`` (``batch_size`` envs at a time) and return, per seed,
    ``record(info)`` of every step run. ``prompt_text``: the task text the policy picks its prompt by
    (``config.prompt_task``, only for a policy with ``use_prompt``; None = the env's own task text chooses, as
    in lerobot-eval); the policy is always given the env's own task text (``observation["task"]``).

    A batch stops once ``reached`` holds for a record of every episode in it (never with ``full_length``:
    then every episode runs to the env's step limit, or until the env ends it). ``prompt_seed``: seed the
    policy's prompt draws (``config.seed``, with ``prompt_sampling='random'``) with ``prompt_seed + i`` for
    the batch starting at the ``i``-th seed, instead of the policy's own seed at every batch: a row's own
    draws. ``record_step(env, action, info)``: kept instead of ``record(info)`` when given, for a trace that
    needs the simulator or the executed action (e.g. ``benchmarks/icl_release_trace.py``); ``reached`` then
    reads what it returns. The policy's ``prompt_task`` and ``seed`` are restored afterwards."""
    from lerobot.envs.factory import make_env_pre_post_processors
    from lerobot.envs.utils import preprocess_observation

    cfg = run_past_success(env_cfg, env_task)
    env_pre, env_post = make_env_pre_post_processors(env_cfg=cfg, policy_cfg=policy.config)
    old_prompt_task = policy.config.prompt_task
    old_seed = getattr(policy.config, "seed", None)
    out: list[list] = []
    envs = [cfg.make_single_env(render_mode=None) for _ in range(min(batch_size, len(seeds)))]
    try:
        policy.config.prompt_task = prompt_text if getattr(policy.config, "use_prompt", False) else None
        for start in range(0, len(seeds), len(envs)):
            chunk = seeds[start:start + len(envs)]
            active = envs[:len(chunk)]
            obs = [e.reset(seed=s)[0] for e, s in zip(active, chunk, strict=True)]
            if prompt_seed is not None:
                policy.config.seed = int(prompt_seed) + start  # the prompt sampler reseeds from it on reset()
            policy.reset()
            history: list[list] = [[] for _ in chunk]  # record(info) of every step run
            ended = np.zeros(len(chunk), dtype=bool)  # the env ended the episode (step limit, failure)
            done = np.zeros(len(chunk), dtype=bool)
            for _t in range(cfg.episode_length):
                batch = {k: np.stack([o[k] for o in obs]) for k in obs[0] if k != "pixels"}
                if "pixels" in obs[0]:
                    batch["pixels"] = {c: np.stack([o["pixels"][c] for o in obs]) for c in obs[0]["pixels"]}
                observation = preprocess_observation(batch)
                observation["task"] = [e.task_description for e in active]
                observation = preprocessor(env_pre(observation))
                with torch.inference_mode():
                    action = policy.select_action(observation)
                action = env_post({"action": postprocessor(action)})["action"].to("cpu").numpy()
                for i, env in enumerate(active):
                    if ended[i]:
                        continue
                    o, _r, term, trunc, info = env.step(action[i])
                    obs[i] = o
                    history[i].append(record(info) if record_step is None else record_step(env, action[i], info))
                    done[i] |= bool(reached(history[i][-1]))
                    ended[i] = term or trunc
                if ended.all() or (done.all() and not full_length):
                    break
            out += history
    finally:
        policy.config.prompt_task = old_prompt_task
        if prompt_seed is not None:
            policy.config.seed = old_seed
        for e in envs:
            e.close()
    return out


def replay_records(env_cfg, env_task: str, seeds: Sequence[int], prompt_actions: Sequence[np.ndarray], *,
                   record: Callable[[dict], object], reached: Callable[[object], bool],
                   full_length: bool = False) -> list[list]:
    """Execute prompt demonstrations' recorded actions open-loop on new layouts (seed ``seeds[i]`` replays
    ``prompt_actions[i % len]``) and return, per seed, ``record(info)`` of every step run. An episode stops at
    the first record that ``reached`` (never with ``full_length``: then all of the demonstration's actions
    are replayed, up to the env's step limit), or when the env ends it."""
    cfg = run_past_success(env_cfg, env_task)
    env = cfg.make_single_env(render_mode=None)
    out = []
    try:
        for i, seed in enumerate(seeds):
            env.reset(seed=seed)
            actions = prompt_actions[i % len(prompt_actions)]
            history = []
            for n in range(1, min(len(actions), cfg.episode_length) + 1):
                _o, _r, term, trunc, info = env.step(actions[n - 1])
                history.append(record(info))
                if term or trunc or (not full_length and reached(history[-1])):
                    break
            out.append(history)
    finally:
        env.close()
    return out


def share(k: int, n: int) -> dict:
    """``k`` of ``n`` with its rate and 95% Wilson interval ((0, 1) when ``n`` is 0)."""
    return {"k": int(k), "n": int(n), "rate": k / n if n else 0.0, "ci95": list(wilson(k, n))}


def independent_rollout_seeds(purpose: str, held_out: bool, k: int, n: int) -> list[int]:
    """Seeds of ``n`` rollouts of the ``k``-th variant of a column for a row that must be independent of the
    paired rows (the families' ``rollout_seeds``: 1000 a variant from the start of the column's block, 0
    trained, 50000 held-out): ``INDEPENDENT_OFFSET`` (20000) further into the same block of the same
    ``purpose`` range, 1000 a variant. Disjoint from every paired row's seeds of either column with up to 1000
    seeds a variant (20 variants a column), and never outside the range (``lerobot_histat.seeds.seeds``
    refuses to spill)."""
    if purpose not in ROLLOUT_RANGES:
        raise ValueError(f"rollout seeds come from {ROLLOUT_RANGES}, not {purpose!r}")
    if not 0 < n <= SEEDS_PER_PAIR or k < 0:
        raise ValueError(f"{n} seeds for pair {k}: need 1-{SEEDS_PER_PAIR} seeds a pair and k >= 0")
    block = 50_000 if held_out else 0
    offset = block + INDEPENDENT_OFFSET + SEEDS_PER_PAIR * k
    if offset + n > block + 50_000:
        raise ValueError(f"pair {k} with {n} seeds leaves the column's block of the {purpose!r} range")
    return range_seeds(purpose, n, offset)


def other_variant(variant, pool: Sequence, k: int):
    """The k-th variant of ``pool`` other than ``variant`` (round-robin), for "prompt of another task" rows."""
    others = [v for v in pool if v != variant]
    return others[k % len(others)]
