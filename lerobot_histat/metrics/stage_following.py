"""Does a policy build the tower its prompt shows? StackOrder rollouts scored per stage by the simulator.

On StackOrder the observation is the same for all six tower orders (bottom, middle, top), so one rollout can be
scored against any of them: every step the scene's ``info["on"]`` (3 x 3 booleans, cube i resting on cube j,
colour order) is kept, and :func:`track_stages` turns the sequence into the stages completed
(``stack_order.stages_completed``: 1 = the middle cube on the bottom one, 2 = the top cube on the middle one
while stage 1 holds) of the JUDGED order (the prompt's; the env's when there is no prompt) and, beside it, of
the env's order. An episode stops as soon as the judged order has both stages, or, with ``full_length``,
only at the env's step limit (the env never ends it at its own success, ``terminate_on_success=False``: with
a prompt of another order the env's success is not what the episode is judged by).

:func:`summarise_stages` reports, per cell, the share of episodes that reached stage 1 and stage 2 of the
judged order (with the right prompt: the env's; with a prompt of another order: *followed the prompt*) and of
the env's order (with another order's prompt: *did the env's order*), each with its 95% Wilson interval; and
with ``full_length``, of the episodes that completed both stages at some step, the share still at two
stages at the last step (a policy that knocks its tower over is told from one that stays done).

The loops are :mod:`lerobot_histat.metrics.rollouts`' (lerobot-eval's, with the bookkeeping here).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lerobot_histat.envs.families.stack_order import HEIGHTS, STACK_ORDER, StackOrderFamily
from lerobot_histat.metrics.rollouts import replay_records, rollout_records, share

__all__ = ["N_STAGES", "StageOutcome", "family_env_config", "replay_stage_prompts", "run_stage_episodes",
           "summarise_stages", "track_stages"]

#: stages of a tower order: the middle cube on the bottom one, then the top cube on the middle one
N_STAGES = len(HEIGHTS) - 1


def _no_steps() -> list[int | None]:
    return [None] * N_STAGES


@dataclass
class StageOutcome:
    seed: int
    env_task: str
    #: the order the prompt shows (None: no prompt, e.g. the BC-Transformer or the oracle)
    prompt_task: str | None
    #: the most stages of the judged order (the prompt's, else the env's) at any step (0, 1 or 2)
    max_stages: int
    #: first step (1-based) at which the judged order had at least stage 1, stage 2; None where never
    stage_first_steps: list[int | None]
    #: stages of the judged order at the last step run
    stages_at_end: int
    #: steps the episode ran (to the judged order's 2 stages, else the env's step limit or its end)
    steps_run: int
    #: the episode ran to the env's step limit (``full_length=True``), not stopped at the 2 stages
    full_length: bool = False
    # -- the env's own order, tracked over the same steps (the same as the judged one's with the right prompt)
    env_max_stages: int = 0
    env_stage_first_steps: list[int | None] = field(default_factory=_no_steps)
    env_stages_at_end: int = 0
    #: stages of the judged order and of the env's at every step run, one digit a step (e.g. ``"0011122"``)
    stages_per_step: str = ""
    env_stages_per_step: str = ""

    @property
    def judged_task(self) -> str:
        """The order the episode is judged by: the prompt's, or the env's when there is no prompt."""
        return self.prompt_task if self.prompt_task is not None else self.env_task

    def reached(self, stage: int) -> bool:
        """The judged order had at least ``stage`` stages at some step."""
        return self.max_stages >= stage

    def env_reached(self, stage: int) -> bool:
        """The env's order had at least ``stage`` stages at some step."""
        return self.env_max_stages >= stage

    @property
    def stayed_done(self) -> bool | None:
        """Full-length episodes that completed both stages of the judged order: still both at the last step
        (None: not run to full length, or never completed)."""
        if not self.full_length or not self.reached(N_STAGES):
            return None
        return self.stages_at_end == N_STAGES


def _first_steps(trace: list[int]) -> list[int | None]:
    return [next((n for n, s in enumerate(trace, start=1) if s >= stage), None)
            for stage in range(1, N_STAGES + 1)]


def track_stages(on_seq, env_task: str, prompt_task: str | None, seed: int = 0, full_length: bool = True,
                 family: StackOrderFamily = STACK_ORDER) -> StageOutcome:
    """The outcome of one episode from its per-step ``info["on"]`` (3 x 3 booleans, one per step run), as the
    rollout loops score it: per step the stages of the judged order (the prompt's, else the env's) and of the
    env's order; the most stages at any step, the first step of each stage and the stages at the last step.
    Without ``full_length`` the sequence is read up to the first step the judged order has both stages only,
    as the loops stop there (episodes of a batch that stopped are stepped on while the others run)."""
    judged = family.variants[prompt_task if prompt_task is not None else env_task]
    env_v = family.variants[env_task]
    trace: list[int] = []
    env_trace: list[int] = []
    for on in on_seq:
        on = np.asarray(on, dtype=bool).reshape(3, 3)
        trace.append(family.stages_completed(on, judged))
        env_trace.append(family.stages_completed(on, env_v))
        if not full_length and trace[-1] == N_STAGES:
            break
    return StageOutcome(
        seed=int(seed), env_task=env_task, prompt_task=prompt_task, max_stages=max(trace, default=0),
        stage_first_steps=_first_steps(trace), stages_at_end=trace[-1] if trace else 0, steps_run=len(trace),
        full_length=bool(full_length), env_max_stages=max(env_trace, default=0),
        env_stage_first_steps=_first_steps(env_trace), env_stages_at_end=env_trace[-1] if env_trace else 0,
        stages_per_step="".join(map(str, trace)), env_stages_per_step="".join(map(str, env_trace)))


def family_env_config(task_in_state: bool = False):
    """The StackOrder env config the in-context measurements use (state observations, the family's step limit;
    ``task_in_state``: the oracle's, with a cube one-hot per height); pass it with a task to
    :func:`run_stage_episodes`."""
    from lerobot_histat.envs.maniskill import ManiSkillEnvConfig

    return ManiSkillEnvConfig(task=STACK_ORDER.train[0].task, obs_type="state", task_in_state=task_in_state)


def _on_record(info: dict) -> np.ndarray:
    """What the loops keep of a step: ``info["on"]`` (3 x 3 booleans)."""
    return np.asarray(info["on"], dtype=bool).reshape(3, 3)


def _judged_done(judged_task: str, family: StackOrderFamily):
    v = family.variants[judged_task]
    return lambda on: family.stages_completed(on, v) == N_STAGES


def run_stage_episodes(policy, preprocessor, postprocessor, env_cfg, env_task: str, seeds: list[int],
                       prompt_task: str | None = None, batch_size: int = 10, full_length: bool = False,
                       prompt_seed: int | None = None, family: StackOrderFamily = STACK_ORDER) -> list[StageOutcome]:
    """Roll ``policy`` out on ``env_task`` from ``seeds`` (``batch_size`` envs at a time), prompted with a
    demonstration of ``prompt_task`` (the policy's active prompt library must hold one; None = the env's own
    task text chooses; the BC and oracle baselines ignore it), and score every episode per stage
    (:func:`track_stages`). The policy is always given the env's own task text; ``prompt_task`` only picks
    the prompt. A batch stops once every episode in it has both stages of its judged order (never with
    ``full_length``). ``prompt_seed``: the row's own prompt draws (``rollouts.rollout_records``)."""
    prompt_text = None if prompt_task is None else family.variants[prompt_task].description
    judged = prompt_task if prompt_task is not None else env_task
    histories = rollout_records(policy, preprocessor, postprocessor, env_cfg, env_task, seeds, record=_on_record,
                                reached=_judged_done(judged, family), prompt_text=prompt_text,
                                batch_size=batch_size, full_length=full_length, prompt_seed=prompt_seed)
    return [track_stages(h, env_task, prompt_task, s, full_length, family)
            for s, h in zip(seeds, histories, strict=True)]


def replay_stage_prompts(env_cfg, env_task: str, seeds: list[int], prompt_actions: list[np.ndarray],
                         prompt_task: str, full_length: bool = False,
                         family: StackOrderFamily = STACK_ORDER) -> list[StageOutcome]:
    """Execute prompt demonstrations' recorded actions open-loop on new layouts (seed ``seeds[i]`` replays
    ``prompt_actions[i % len]``), scored per stage of the prompt's order; stopped at its two stages, or with
    ``full_length`` after all of the demonstration's actions (a demonstration is shorter than the step limit)."""
    histories = replay_records(env_cfg, env_task, seeds, prompt_actions, record=_on_record,
                               reached=_judged_done(prompt_task, family), full_length=full_length)
    return [track_stages(h, env_task, prompt_task, s, full_length, family)
            for s, h in zip(seeds, histories, strict=True)]


def _median(values: list) -> float | None:
    return float(np.median(values)) if values else None


def summarise_stages(outcomes: list[StageOutcome]) -> dict:
    """Counts and 95% Wilson intervals per cell: ``stage_1``, ``stage_2`` (episodes whose judged order, the
    prompt's else the env's, reached the stage at some step), ``env_stage_1``, ``env_stage_2`` (the env's
    order), and the median first step of each judged stage. When episodes ran to full length also:
    ``completed_both`` (of those episodes, the ones with both judged stages at some step) and
    ``still_done_at_end`` (of THOSE, the ones still at both stages at the last step), and per stage
    ``stage_<k>_standing_at_end`` (of the episodes that reached stage k at some step, the ones still at stage k
    or beyond at the last step: a stage that was built and then knocked down, or taken apart, counts out)."""
    n = len(outcomes)
    res: dict = {"n": n}
    for stage in range(1, N_STAGES + 1):
        res[f"stage_{stage}"] = share(sum(o.reached(stage) for o in outcomes), n)
        res[f"env_stage_{stage}"] = share(sum(o.env_reached(stage) for o in outcomes), n)
        res[f"stage_{stage}_first_step_median"] = _median(
            [o.stage_first_steps[stage - 1] for o in outcomes if o.reached(stage)])
    full = [o for o in outcomes if o.full_length]
    if full:
        completed = [o for o in full if o.reached(N_STAGES)]
        res["full_length"] = len(full)
        res["completed_both"] = share(len(completed), len(full))
        res["still_done_at_end"] = share(sum(bool(o.stayed_done) for o in completed), len(completed))
        for stage in range(1, N_STAGES + 1):
            built = [o for o in full if o.reached(stage)]
            res[f"stage_{stage}_standing_at_end"] = share(sum(o.stages_at_end >= stage for o in built), len(built))
    return res
