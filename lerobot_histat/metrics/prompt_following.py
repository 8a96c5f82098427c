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

**Does it stay done?** With ``full_length=True`` an episode is not stopped at the first placement: it runs to
the env's step limit (the env never ends it at success, ``terminate_on_success=False``), and the outcome also
records whether the prompt's pair (the env's when there is no prompt) was placed at any step, the first step it
was, and whether it is still placed at the last step; :func:`summarise` then reports, of the episodes that
placed it, the share still placed at the end. A policy that undoes its work (picks the cube up again, knocks it
out) is told from one that stays done, which the simulator's early stop hides.

**Independent rows.** :func:`independent_rollout_seeds` gives rollout seeds disjoint from the family's own
(:meth:`TaskFamily.rollout_seeds`, which every paired row shares), inside the same validation or test range, so
that a row measured on them is evidence independent of the right-prompt row's.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from lerobot_histat.envs.families.cube_to_zone import CUBE_TO_ZONE, TaskVariant
from lerobot_histat.metrics.rollouts import (  # noqa: F401  (INDEPENDENT_OFFSET...: this module's names too)
    INDEPENDENT_OFFSET,
    ROLLOUT_RANGES,
    SEEDS_PER_PAIR,
    independent_rollout_seeds,
    other_variant,
    replay_records,
    rollout_records,
    share,
)
from lerobot_histat.metrics.stats import wilson_interval

logger = logging.getLogger(__name__)

__all__ = ["EpisodeOutcome", "named_cube_to_zone_cm", "run_prompted_episodes", "replay_prompts", "summarise",
           "other_pair", "independent_rollout_seeds", "track_episode"]


@dataclass
class EpisodeOutcome:
    seed: int
    env_task: str
    #: the pair the prompt shows (None: no prompt, e.g. the BC-Transformer or the oracle)
    prompt_task: str | None
    #: the first pair placed, as a task id, or None
    placed: str | None
    #: steps until that first placement (the steps run when nothing was placed)
    steps: int
    # -- set only when the episode ran to the env's full length (``full_length=True``); None otherwise --
    full_length: bool = False
    #: steps the episode ran (the env's step limit, unless the env ended it earlier, e.g. a failure)
    steps_run: int | None = None
    #: first step (1-based) at which the prompt's pair (the env's without a prompt) was placed, None if never
    prompt_task_first_step: int | None = None
    #: whether that pair is still placed at the last step
    prompt_task_at_end: bool | None = None
    #: every pair placed at the last step (task ids)
    placed_at_end: list[str] | None = None
    #: whether that pair was placed, one digit a step (``"00011110"``): when a policy undid its work
    prompt_task_per_step: str | None = None

    @property
    def did_env_task(self) -> bool:
        return self.placed == self.env_task

    @property
    def followed_prompt(self) -> bool:
        return self.prompt_task is not None and self.placed == self.prompt_task

    @property
    def judged_task(self) -> str:
        """The pair "stays done" is judged by: the prompt's, or the env's when there is no prompt."""
        return self.prompt_task if self.prompt_task is not None else self.env_task

    @property
    def completed_prompt_task(self) -> bool | None:
        """Full-length episodes: the judged pair was placed at some step (None: not run to full length)."""
        return self.prompt_task_first_step is not None if self.full_length else None


def named_cube_to_zone_cm(state: np.ndarray, variant: TaskVariant) -> float:
    """Horizontal distance, in cm, from the variant's cube to its zone's centre in an ``environment_state``."""
    from lerobot_histat.envs.maniskill import state_block

    cube = state_block(state, variant.task, f"{variant.cube}_cube_pose")[:2]
    zone = state_block(state, variant.task, f"{variant.zone}_zone_pos")[:2]
    return round(100 * float(np.linalg.norm(cube - zone)), 2)


def _pair_index(task: str) -> tuple[int, int]:
    """(cube, zone) row and column of ``task`` in ``info["placed"]``."""
    v = CUBE_TO_ZONE.variants[task]
    return CUBE_TO_ZONE.cubes.index(v.cube), CUBE_TO_ZONE.zones.index(v.zone)


def _placed_pairs(placed: np.ndarray) -> list[str]:
    return [CUBE_TO_ZONE.variant(CUBE_TO_ZONE.cubes[c], CUBE_TO_ZONE.zones[z]).task for c, z in np.argwhere(placed)]


def track_episode(placed_seq, env_task: str, prompt_task: str | None, seed: int = 0,
                  full_length: bool = True) -> EpisodeOutcome:
    """The outcome of one episode from its per-step ``info["placed"]`` (3 x 3 booleans, one per step run), as
    the rollout loops score it: the first pair placed (and the step), and with ``full_length`` whether the
    judged pair (the prompt's, else the env's) was placed at any step, the first such step, and at the last.
    Without ``full_length`` the sequence is read up to the first placement only, as those loops stop there."""
    ci, zi = _pair_index(prompt_task if prompt_task is not None else env_task)
    first, steps, first_step, at_end, at_end_pairs, n, trace = None, 0, None, None, None, 0, []
    for n, placed in enumerate(placed_seq, start=1):
        placed = np.asarray(placed, dtype=bool)
        if first is None:
            steps, first = n, _first_placed(placed)
            if first is not None and not full_length:
                break
        if full_length:
            at_end = bool(placed[ci, zi])
            trace.append("1" if at_end else "0")
            if at_end and first_step is None:
                first_step = n
            at_end_pairs = _placed_pairs(placed)
    if not full_length:
        return EpisodeOutcome(seed, env_task, prompt_task, first, steps)
    return EpisodeOutcome(seed, env_task, prompt_task, first, steps, full_length=True, steps_run=n,
                          prompt_task_first_step=first_step, prompt_task_at_end=at_end, placed_at_end=at_end_pairs,
                          prompt_task_per_step="".join(trace))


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


def _placed_record(info: dict) -> np.ndarray:
    """What the loops keep of a step: ``info["placed"]`` (3 x 3 booleans)."""
    return np.asarray(info["placed"], dtype=bool)


def _any_placed(placed: np.ndarray) -> bool:
    return bool(np.any(placed))


def run_prompted_episodes(policy, preprocessor, postprocessor, env_cfg, env_task: str, seeds: list[int],
                          prompt_task: str | None = None, batch_size: int = 10, full_length: bool = False,
                          prompt_seed: int | None = None) -> list[EpisodeOutcome]:
    """Roll ``policy`` out on ``env_task`` from ``seeds`` (``batch_size`` envs at a time), prompted with a
    demonstration of ``prompt_task`` (the policy's active prompt library must hold one; None = the env's own
    task text chooses, as in lerobot-eval). The oracle and BC baselines ignore the prompt. The policy is
    always given the env's own task text (``observation["task"]``); ``prompt_task`` only picks the prompt.
    The loop is :func:`lerobot_histat.metrics.rollouts.rollout_records`; a batch stops once every episode in
    it placed some pair.

    ``full_length``: run every episode to the env's step limit instead of stopping at the first placement, and
    record whether the prompt's pair stays placed (:func:`track_episode`). ``prompt_seed``: seed the policy's
    prompt draws (``config.seed``, with ``prompt_sampling='random'``) with ``prompt_seed + i`` for the batch
    starting at the ``i``-th seed, instead of the policy's own seed at every batch: a row's own draws."""
    prompt_text = None if prompt_task is None else CUBE_TO_ZONE.variants[prompt_task].description
    histories = rollout_records(policy, preprocessor, postprocessor, env_cfg, env_task, seeds,
                                record=_placed_record, reached=_any_placed, prompt_text=prompt_text,
                                batch_size=batch_size, full_length=full_length, prompt_seed=prompt_seed)
    return [track_episode(h, env_task, prompt_task, s, full_length) for s, h in zip(seeds, histories, strict=True)]


def replay_prompts(env_cfg, env_task: str, seeds: list[int], prompt_actions: list[np.ndarray],
                   prompt_task: str, full_length: bool = False) -> list[EpisodeOutcome]:
    """Execute prompt demonstrations' recorded actions open-loop on new layouts (seed ``seeds[i]`` replays
    ``prompt_actions[i % len]``). ``full_length``: replay all of the demonstration's actions (up to the env's
    step limit; a demonstration is shorter, so its episode ends with its last action) instead of stopping at
    the first placement, and record whether the prompt's pair stays placed."""
    histories = replay_records(env_cfg, env_task, seeds, prompt_actions, record=_placed_record,
                               reached=_any_placed, full_length=full_length)
    return [track_episode(h, env_task, prompt_task, s, full_length) for s, h in zip(seeds, histories, strict=True)]


def summarise(outcomes: list[EpisodeOutcome]) -> dict:
    """Counts and 95% Wilson intervals: env's task done, prompt followed, nothing placed (by the first pair
    placed). When episodes ran to full length also: ``completed_prompt_task`` (of those episodes, the ones that
    placed the prompt's pair, the env's without a prompt, at some step), ``still_done_at_end`` (of THOSE, the
    ones where it is still placed at the last step: the share that stays done) and the median first step."""
    n = len(outcomes)
    res: dict = {"n": n}
    for name, k in (("did_env_task", sum(o.did_env_task for o in outcomes)),
                    ("followed_prompt", sum(o.followed_prompt for o in outcomes)),
                    ("placed_nothing", sum(o.placed is None for o in outcomes))):
        lo, hi = wilson_interval(k, n) if n else (0.0, 1.0)
        res[name] = {"k": k, "rate": k / n if n else 0.0, "ci95": [lo, hi]}
    full = [o for o in outcomes if o.full_length]
    if full:
        completed = [o for o in full if o.completed_prompt_task]
        res["full_length"] = len(full)
        res["completed_prompt_task"] = share(len(completed), len(full))
        res["still_done_at_end"] = share(sum(bool(o.prompt_task_at_end) for o in completed), len(completed))
        res["first_completed_step_median"] = (float(np.median([o.prompt_task_first_step for o in completed]))
                                              if completed else None)
    return res


def other_pair(variant: TaskVariant, pool: list[TaskVariant], k: int) -> TaskVariant:
    """The k-th pair of ``pool`` other than ``variant`` (round-robin), for "prompt of another pair" rows."""
    return other_variant(variant, pool, k)
