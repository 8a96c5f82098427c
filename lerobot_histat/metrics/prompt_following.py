"""Does a policy do the task its prompt shows? Rollouts on the CubeToZone family, judged by the simulator.

On CubeToZone the observation is the same for all nine (cube, zone) pairs, so one rollout can be scored
against any of them: each episode records the FIRST pair the simulator sees placed (a cube resting, released,
in a zone; ``info["placed"]``) and stops there, or ``None`` when nothing was placed within the step limit.
An episode *does the env's task* when that pair is the env's, and *follows the prompt* when it is the
prompt's. With the right prompt both are the same; with a prompt of another pair they tell a policy that reads
its prompt from one that acts on something else.

The loop is lerobot-eval's (``lerobot.scripts.lerobot_eval.rollout``): LeRobot's observation conversion, the
env's task text, the policy's own pre- and post-processors, ``select_action`` once per step; only the
bookkeeping differs (lerobot-eval keeps ``is_success`` alone).

Two reference rows come without a policy: :func:`replay_prompts` executes a prompt demonstration's actions
open-loop in a new layout (a floor: a policy must do better than copying its prompt).
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import numpy as np
import torch

from lerobot_histat.envs.families.cube_to_zone import CUBE_TO_ZONE, TaskVariant
from lerobot_histat.metrics.stats import wilson_interval

logger = logging.getLogger(__name__)

__all__ = ["EpisodeOutcome", "named_cube_to_zone_cm", "run_prompted_episodes", "replay_prompts", "summarise",
           "other_pair"]


@dataclass
class EpisodeOutcome:
    seed: int
    env_task: str
    #: the pair the prompt shows (None: no prompt, e.g. the BC-Transformer or the oracle)
    prompt_task: str | None
    #: the first pair placed, as a task id, or None
    placed: str | None
    steps: int

    @property
    def did_env_task(self) -> bool:
        return self.placed == self.env_task

    @property
    def followed_prompt(self) -> bool:
        return self.prompt_task is not None and self.placed == self.prompt_task


def named_cube_to_zone_cm(state: np.ndarray, variant: TaskVariant) -> float:
    """Horizontal distance, in cm, from the variant's cube to its zone's centre in an ``environment_state``."""
    from lerobot_histat.envs.maniskill import state_block

    cube = state_block(state, variant.task, f"{variant.cube}_cube_pose")[:2]
    zone = state_block(state, variant.task, f"{variant.zone}_zone_pos")[:2]
    return round(100 * float(np.linalg.norm(cube - zone)), 2)


def _first_placed(placed: np.ndarray) -> str | None:
    """Task id of a placed pair (row-major first if several at once), or None."""
    idx = np.argwhere(placed)
    if not len(idx):
        return None
    c, z = idx[0]
    return CUBE_TO_ZONE.variant(CUBE_TO_ZONE.cubes[c], CUBE_TO_ZONE.zones[z]).task


def family_env_config(task_in_state: bool = False):
    """The CubeToZone env config the in-context measurements use (state observations; ``task_in_state``: the
    oracle's, with the pair's one-hots); pass it with a task to :func:`run_prompted_episodes`."""
    from lerobot_histat.envs.maniskill import ManiSkillEnvConfig

    return ManiSkillEnvConfig(task=CUBE_TO_ZONE.train[0].task, obs_type="state", task_in_state=task_in_state)


def _family_env_config(env_cfg, task: str):
    """The env config for ``task``, running past success (we stop at the first placement ourselves)."""
    return dataclasses.replace(env_cfg, task=task, terminate_on_success=False, features={}, features_map={})


def run_prompted_episodes(policy, preprocessor, postprocessor, env_cfg, env_task: str, seeds: list[int],
                          prompt_task: str | None = None, batch_size: int = 10) -> list[EpisodeOutcome]:
    """Roll ``policy`` out on ``env_task`` from ``seeds`` (``batch_size`` envs at a time), prompted with a
    demonstration of ``prompt_task`` (the policy's active prompt library must hold one; None = the env's own
    task text chooses, as in lerobot-eval). The oracle and BC baselines ignore the prompt."""
    from lerobot.envs.factory import make_env_pre_post_processors
    from lerobot.envs.utils import preprocess_observation

    cfg = _family_env_config(env_cfg, env_task)
    env_pre, env_post = make_env_pre_post_processors(env_cfg=cfg, policy_cfg=policy.config)
    prompt_text = None if prompt_task is None else CUBE_TO_ZONE.variants[prompt_task].description
    old_prompt_task = policy.config.prompt_task
    out: list[EpisodeOutcome] = []
    envs = [cfg.make_single_env(render_mode=None) for _ in range(min(batch_size, len(seeds)))]
    try:
        policy.config.prompt_task = prompt_text if getattr(policy.config, "use_prompt", False) else None
        for start in range(0, len(seeds), len(envs)):
            chunk = seeds[start:start + len(envs)]
            active = envs[:len(chunk)]
            obs = [e.reset(seed=s)[0] for e, s in zip(active, chunk, strict=True)]
            policy.reset()
            placed: list[str | None] = [None] * len(chunk)
            steps = [0] * len(chunk)
            done = np.zeros(len(chunk), dtype=bool)
            for t in range(cfg.episode_length):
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
                    o, _r, _term, _trunc, info = env.step(action[i])
                    obs[i] = o
                    if not done[i]:
                        steps[i] = t + 1
                        placed[i] = _first_placed(info["placed"])
                        done[i] = placed[i] is not None
                if done.all():
                    break
            out += [EpisodeOutcome(s, env_task, prompt_task, p, n)
                    for s, p, n in zip(chunk, placed, steps, strict=True)]
    finally:
        policy.config.prompt_task = old_prompt_task
        for e in envs:
            e.close()
    return out


def replay_prompts(env_cfg, env_task: str, seeds: list[int], prompt_actions: list[np.ndarray],
                   prompt_task: str) -> list[EpisodeOutcome]:
    """Execute prompt demonstrations' recorded actions open-loop on new layouts (seed ``seeds[i]`` replays
    ``prompt_actions[i % len]``)."""
    cfg = _family_env_config(env_cfg, env_task)
    env = cfg.make_single_env(render_mode=None)
    out = []
    try:
        for i, seed in enumerate(seeds):
            env.reset(seed=seed)
            actions = prompt_actions[i % len(prompt_actions)]
            placed, n = None, 0
            for n in range(1, min(len(actions), cfg.episode_length) + 1):
                _o, _r, _term, _trunc, info = env.step(actions[n - 1])
                placed = _first_placed(info["placed"])
                if placed is not None:
                    break
            out.append(EpisodeOutcome(seed, env_task, prompt_task, placed, n))
    finally:
        env.close()
    return out


def summarise(outcomes: list[EpisodeOutcome]) -> dict:
    """Counts and 95% Wilson intervals: env's task done, prompt followed, nothing placed."""
    n = len(outcomes)
    res: dict = {"n": n}
    for name, k in (("did_env_task", sum(o.did_env_task for o in outcomes)),
                    ("followed_prompt", sum(o.followed_prompt for o in outcomes)),
                    ("placed_nothing", sum(o.placed is None for o in outcomes))):
        lo, hi = wilson_interval(k, n) if n else (0.0, 1.0)
        res[name] = {"k": k, "rate": k / n if n else 0.0, "ci95": [lo, hi]}
    return res


def other_pair(variant: TaskVariant, pool: list[TaskVariant], k: int) -> TaskVariant:
    """The k-th pair of ``pool`` other than ``variant`` (round-robin), for "prompt of another pair" rows."""
    others = [v for v in pool if v != variant]
    return others[k % len(others)]
