"""Suite budgets. ``tiny`` checks the plumbing (seconds per run, in the default test suite), ``cpu`` is
what a 2-core CPU machine can finish in sittings of a few hours, ``gpu`` is the paper's ManiSkill budget
(30K iterations, section IV-A) with the policies at their default size."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Profile:
    name: str
    #: demonstrations recorded per task (per training pair for the in-context family)
    demos: int
    steps: int
    batch_size: int
    #: evaluation episodes per run and task column (split over the pairs for the in-context family)
    eval_episodes: int
    eval_batch_size: int
    #: lerobot-train --seed of each repetition
    train_seeds: tuple[int, ...]
    device: str = "cpu"
    num_workers: int = 2
    #: prompt demonstrations per pair for the in-context family
    prompt_demos: int = 5
    #: options added to every run of a policy type (model size for ``tiny``)
    policy_args: dict[str, tuple[str, ...]] | None = None
    #: the ACT family's recipe, LeRobot ACT and act_histat alike: lr and chunking (an ``act_search`` grid
    #: point replaces it with its own); () = ACT's own defaults
    act_args: tuple[str, ...] = ()
    #: recorder worker processes (0 = every core)
    record_workers: int = 0
    #: convergence (Table X): demonstrations recorded on validation seeds per task (per training pair), and a
    #: checkpoint every ``val_every`` steps of the runs the runtime table compares, each scored on them
    #: (:func:`lerobot_histat.metrics.validation_loss.validation_l1`; prompts come from the other validation
    #: demonstrations of the task, so at least 2 per task); 0 = not measured
    val_demos: int = 0
    val_every: int = 0
    #: batches of ``batch_size`` frames each checkpoint is scored on
    val_batches: int = 8
    #: training steps of a task that needs its own budget (every configuration of that task gets it)
    task_steps: dict[str, int] | None = None
    #: ManiSkill's physics for recording and lerobot-eval of the maniskill tasks (``--env.sim_backend``;
    #: robosuite has no such option). Pinned to the CPU's PhysX: the env's default, ``auto``, switches to
    #: ``physx_cuda`` whenever torch sees a GPU, which would simulate a ``gpu`` profile's data and
    #: evaluations with other physics than every CPU result. None = no option (the env's default)
    sim_backend: str | None = "physx_cpu"

    def steps_for(self, task: str) -> int:
        return (self.task_steps or {}).get(task, self.steps)

    def args_for(self, policy_type: str, act_args: tuple[str, ...] | None = None) -> tuple[str, ...]:
        """Options the profile adds to a run of ``policy_type``; ``act_args`` (an ACT search point) replaces
        the profile's own ACT recipe (lr and chunking)."""
        extra = (self.policy_args or {}).get(policy_type, ())
        chunking = self.act_args if act_args is None else act_args
        return (*extra, *(chunking if policy_type in ("act", "act_histat") else ()))


_TINY_ICRT = ("--policy.d_model=32", "--policy.n_layers=1", "--policy.n_heads=2", "--policy.state_hidden_dim=32",
              "--policy.action_proj_hidden_dim=32", "--policy.head_hidden_dim=32", "--policy.max_prompt_steps=8",
              "--policy.n_query_steps=4", "--policy.scheduler_warmup_steps=1")


def act_lr(lr: str) -> tuple[str, ...]:
    """An ACT learning rate, for the transformer and the (camera) backbone alike: ACT's AdamW preset has no
    warm-up or schedule, and its own lr (1e-5 for both) is sized for long training on real robots."""
    return (f"--policy.optimizer_lr={lr}", f"--policy.optimizer_lr_backbone={lr}")


#: the ``cpu`` profile's ACT family (LeRobot ACT and act_histat alike): 256 wide with a 1024 feed-forward
#: (15x fewer FLOPs a step than ACT's default size with 30-action chunks), chunks of 8 with ACT's temporal
#: ensemble (a PickCube demonstration is ~32 steps long) and lr 1e-4 instead of ACT's preset 1e-5
#: (docs/policies.md#act-env)
CPU_ACT_SIZE = ("--policy.dim_model=256", "--policy.dim_feedforward=1024")
CPU_ACT_RECIPE = (*act_lr("0.0001"), "--policy.chunk_size=8", "--policy.n_action_steps=1",
                  "--policy.temporal_ensemble_coeff=0.01")
_TINY_ACT = ("--policy.dim_model=32", "--policy.n_heads=2", "--policy.dim_feedforward=64",
             "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1")

PROFILES: dict[str, Profile] = {
    "tiny": Profile(name="tiny", demos=2, steps=4, batch_size=2, eval_episodes=1, eval_batch_size=1,
                    train_seeds=(1,), num_workers=0, prompt_demos=1, record_workers=1,
                    policy_args={"icrt_histat": _TINY_ICRT, "act": _TINY_ACT, "act_histat": _TINY_ACT},
                    act_args=("--policy.chunk_size=8", "--policy.n_action_steps=8"),
                    val_demos=2, val_every=2, val_batches=1),
    # 200 demonstrations and 1500 steps: few enough that PickCube's best configuration stays well below
    # 100% success, so differences between configurations can show (docs/suite.md).
    "cpu": Profile(name="cpu", demos=200, steps=1500, batch_size=16, eval_episodes=50, eval_batch_size=10,
                   train_seeds=(1, 2, 3), policy_args={"act": CPU_ACT_SIZE, "act_histat": CPU_ACT_SIZE},
                   act_args=CPU_ACT_RECIPE, val_demos=20, val_every=250,
                   # the in-context family's recipe (make demo-icl), frozen on validation seeds before any
                   # suite run (docs/suite.md)
                   task_steps={"CubeToZone": 3000}),
    "gpu": Profile(name="gpu", demos=1000, steps=30_000, batch_size=64, eval_episodes=50, eval_batch_size=25,
                   train_seeds=(1, 2, 3), device="cuda", num_workers=8,
                   # ACT's documented recipe (its preset lr, written out so that the act_search point with
                   # it trains as the main table's ACT does); not re-chosen since the env-state fix
                   act_args=(*act_lr("1e-05"), "--policy.chunk_size=30", "--policy.n_action_steps=1",
                             "--policy.temporal_ensemble_coeff=0.01"),
                   val_demos=50, val_every=2500, val_batches=16),
}


def get_profile(name: str) -> Profile:
    if name not in PROFILES:
        raise ValueError(f"unknown suite profile {name!r}; choose one of {sorted(PROFILES)}")
    return PROFILES[name]
