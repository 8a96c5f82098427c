"""What the suite runs: the configurations of each of the paper's tables, and the runs they need.

A :class:`Config` is a policy with its options; a :class:`Run` is one config trained on one task with one
training seed. Two tables that need the same config on the same task share its runs (the run id is a
hash of what makes the run), so HiST-AT's default is trained once for the main, ablation and codebook
tables alike.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

from lerobot_histat.envs.families.cube_to_zone import CUBE_TO_ZONE
from lerobot_histat.suite.profiles import Profile, act_lr
from lerobot_histat.tokenizers.histat import HiSTATConfig

TOKENIZERS = ("mlp", "bin", "fast", "vq", "lfq", "lipvq", "histat")  # the paper's column order
TOKENIZER_LABELS = {"mlp": "MLP", "bin": "Bin", "fast": "FAST", "vq": "VQ-VAE", "lfq": "LFQ-VAE",
                    "lipvq": "LipVQ-VAE", "histat": "HiST-AT"}


@dataclass(frozen=True)
class Task:
    """A benchmark task: how its data is recorded and how a checkpoint is evaluated on it."""

    name: str
    env_args: tuple[str, ...]
    #: the in-context family: trained on its training pairs, evaluated per pair with prompts
    family: bool = False

    @property
    def env_type(self) -> str:
        """The LeRobot env type (``--env.type``) the task runs in: ``maniskill`` or ``robosuite``."""
        return next(a.split("=", 1)[1] for a in self.env_args if a.startswith("--env.type="))

    def env_args_for(self, profile: Profile) -> tuple[str, ...]:
        """``env_args`` with the profile's physics pinned, as recording and lerobot-eval get them: ManiSkill's
        ``--env.sim_backend`` (:attr:`Profile.sim_backend`); robosuite has no such option."""
        if self.env_type == "maniskill" and profile.sim_backend:
            return (*self.env_args, f"--env.sim_backend={profile.sim_backend}")
        return self.env_args


TASKS: dict[str, Task] = {
    "PickCube": Task("PickCube", ("--env.type=maniskill", "--env.task=PickCube-v1", "--env.obs_type=state")),
    # the paper's other two ManiSkill tasks, recorded as PickCube is (each task has its own dataset, so
    # StackCube's 14 environment_state values against the others' 10 never meet in one)
    "PushCube": Task("PushCube", ("--env.type=maniskill", "--env.task=PushCube-v1", "--env.obs_type=state")),
    "StackCube": Task("StackCube", ("--env.type=maniskill", "--env.task=StackCube-v1", "--env.obs_type=state")),
    "Lift-UR5e": Task("Lift-UR5e", ("--env.type=robosuite", "--env.task=Lift", "--env.robot=UR5e",
                                    "--env.obs_type=state")),
    "CubeToZone": Task("CubeToZone", ("--env.type=maniskill", "--env.obs_type=state"), family=True),
}


@dataclass(frozen=True)
class Config:
    name: str  # row label in the tables
    policy_type: str
    args: tuple[str, ...] = ()
    #: tokenizer whose trained latents the smoothness table scores (None: no tokenizer to score)
    tokenizer: str | None = None
    #: ACT lr and chunking options replacing the profile's ACT recipe (the ACT search's grid points);
    #: None = the profile's
    act_args: tuple[str, ...] | None = None

    @property
    def uses_prompt(self) -> bool:
        return self.policy_type == "icrt_histat" and "--policy.use_prompt=false" not in self.args


def _non_default(**values) -> tuple[str, ...]:
    """HiST-AT options that differ from its defaults (a default-valued row then shares the default's runs)."""
    default = HiSTATConfig()
    return tuple(f"--policy.tokenizer.{k}={v}" for k, v in values.items() if getattr(default, k) != v)


def icrt(tok: str, *extra: str, name: str | None = None) -> Config:
    return Config(name or f"ICRT + {TOKENIZER_LABELS[tok]}", "icrt_histat",
                  (f"--policy.tokenizer.type={tok}", *extra), tokenizer=tok)


def act_histat(tok: str) -> Config:
    return Config(f"ACT + {TOKENIZER_LABELS[tok]}", "act_histat", (f"--policy.tokenizer.type={tok}",), tokenizer=tok)


#: LeRobot ACT's normalisation with ENV added, passed as a user passes it on the command line. ACT's own
#: mapping names VISUAL, STATE and ACTION only, and LeRobot's normaliser leaves any other feature type raw:
#: without this ``observation.environment_state`` (the cube and goal poses, in metres) reaches ACT
#: unnormalised (docs/policies.md#act-env). act_histat's default mapping has the ENV entry, so its runs need no option.
ACT_NORMALIZATION = ('--policy.normalization_mapping='
                     '{"VISUAL":"MEAN_STD","STATE":"MEAN_STD","ENV":"MEAN_STD","ACTION":"MEAN_STD"}')

#: the ACT family's search grid (on validation seeds, one training seed): LeRobot's lr and two around our
#: policy's, each with ACT's documented chunking (30 actions, temporal ensemble), with the ``cpu`` profile's
#: (8 actions, temporal ensemble; a PickCube demonstration is ~32 steps) and with plain chunks of 10
ACT_SEARCH_LRS = ("1e-05", "0.0001", "0.0003")
ACT_SEARCH_CHUNKING = {
    "chunk 30, temporal ensemble 0.01": ("--policy.chunk_size=30", "--policy.n_action_steps=1",
                                         "--policy.temporal_ensemble_coeff=0.01"),
    "chunk 8, temporal ensemble 0.01": ("--policy.chunk_size=8", "--policy.n_action_steps=1",
                                        "--policy.temporal_ensemble_coeff=0.01"),
    "chunk 10, 10 steps per call": ("--policy.chunk_size=10", "--policy.n_action_steps=10"),
}


def act_search_point(lr: str, chunking: str) -> Config:
    # the point's lr and chunking replace the profile's ACT recipe; the point equal to that recipe then
    # trains exactly as the main table's LeRobot ACT does (one training, two run ids)
    return Config(f"LeRobot ACT, lr {lr}, {chunking}", "act", (ACT_NORMALIZATION,),
                  act_args=(*act_lr(lr), *ACT_SEARCH_CHUNKING[chunking]))


BC_TRANSFORMER = Config("BC-Transformer", "icrt_histat", ("--policy.tokenizer.type=mlp", "--policy.use_prompt=false"))
LEROBOT_ACT = Config("LeRobot ACT", "act", (ACT_NORMALIZATION,))

#: table name -> (title, configurations, tasks)
TABLES: dict[str, tuple[str, tuple[Config, ...], tuple[str, ...]]] = {
    "main": ("Tokenizers inside ICRT, and the policy baselines (the paper's main tables)",
             (*(icrt(t) for t in TOKENIZERS), BC_TRANSFORMER, LEROBOT_ACT),
             ("PickCube", "PushCube", "StackCube", "CubeToZone")),
    # The control for act_histat's action-history input is ACT + MLP: the same executed-action history
    # through a continuous per-action embedding instead of a quantiser.
    "act": ("ACT + tokenizer in place of the cVAE encoder (the paper's ManiSkill table)",
            (*(act_histat(t) for t in TOKENIZERS), LEROBOT_ACT), ("PickCube", "PushCube", "StackCube")),
    # The rows keep each tokenizer's own codebook (LipVQ-VAE 1024 codes, HiST-AT's Z 64 and A 16), as the
    # paper's Table IV compares the methods; the names say so, since codebook size is then a second variable.
    "ablation": ("HiST-AT's components (Table IV)", (
        icrt("lipvq", name="LipVQ-VAE (1024 codes)"),
        icrt("histat", "--policy.tokenizer.hierarchical=false", name="+ spatiotemporal reconstruction (64 codes)"),
        icrt("histat", "--policy.tokenizer.temporal_reconstruction=false",
             name="+ hierarchical clustering (64 -> 16 codes)"),
        icrt("histat", name="+ both (HiST-AT, 64 -> 16 codes)")), ("PickCube",)),
    "act_search": ("LeRobot ACT's lr and chunking, chosen on validation seeds (the ACT rows then use the best)",
                   tuple(act_search_point(lr, c) for c in ACT_SEARCH_CHUNKING for lr in ACT_SEARCH_LRS),
                   ("PickCube",)),
    "codebook": ("Codebook sizes (Table VII) and lambda_temp (Table VIII)", (
        *(icrt("histat", *_non_default(n_sub_codes=z, n_codes=a), name=f"HiST-AT N_z={z}, N_a={a}")
          for z, a in ((32, 16), (64, 16), (64, 32))),
        *(icrt("histat", *_non_default(lambda_temp=lt), name=f"HiST-AT lambda_temp={lt}")
          for lt in (0.002, 0.02, 0.2, 2.0))), ("PickCube",)),
}
#: the tokenizers whose runs the runtime table (Table X) compares, convergence included
CONVERGENCE_TOKENIZERS = ("histat", "lipvq")
#: tables that make a choice: one training seed, evaluated on validation seeds (never on test seeds)
SEARCH_TABLES = frozenset({"act_search"})
#: tables computed from other tables' runs (no runs of their own)
DERIVED_TABLES = {"smoothness": "main", "runtime": "main"}


def table_seeds(name: str, profile: Profile) -> tuple[str, tuple[int, ...]]:
    """The seed range a table's runs are evaluated on, and their training seeds."""
    return ("validation", profile.train_seeds[:1]) if name in SEARCH_TABLES else ("test", profile.train_seeds)


@dataclass(frozen=True)
class Run:
    config: Config
    task: str
    train_seed: int
    profile: Profile
    #: seed range the run is evaluated on (``lerobot_histat.seeds``): "test", or "validation" for a search
    eval_seeds: str = "test"

    def train_args(self) -> tuple[str, ...]:
        """Everything that makes this run's training (the run id hashes it)."""
        defaults = ("--policy.tokenizer.type=histat",) if self.config.policy_type == "icrt_histat" else ()
        own = self.config.args or defaults
        family = ()
        if TASKS[self.task].family and self.config.policy_type == "icrt_histat":
            # the object pointer, and the prompt frames the family's recipe reads
            family = (*CUBE_TO_ZONE.policy_args(use_prompt=self.config.uses_prompt),
                      *([f"--policy.max_prompt_steps={CUBE_TO_ZONE.max_prompt_steps}"]
                        if self.config.uses_prompt and CUBE_TO_ZONE.max_prompt_steps else ()))
        return (f"--policy.type={self.config.policy_type}", *own, *family,
                *self.profile.args_for(self.config.policy_type, self.config.act_args))

    @property
    def scores_smoothness(self) -> bool:
        """Runs whose trained tokenizer the smoothness table (Table IX) scores: tokenizer policies on a single
        task (the table reads the main table's runs; the others are scored too, it costs seconds)."""
        return self.config.policy_type in ("icrt_histat", "act_histat") and not TASKS[self.task].family

    @property
    def steps(self) -> int:
        return self.profile.steps_for(self.task)

    @property
    def measures_convergence(self) -> bool:
        """The runtime table's runs (ICRT + HiST-AT and ICRT + LipVQ-VAE at their defaults) when the profile
        measures convergence: they keep a checkpoint every ``val_every`` steps to score on validation data."""
        return (bool(self.profile.val_every and self.profile.val_demos) and self.config.policy_type == "icrt_histat"
                and self.config.args in {(f"--policy.tokenizer.type={t}",) for t in CONVERGENCE_TOKENIZERS})

    @property
    def training_id(self) -> str:
        """What the training is (task, options, seed, budget): runs with the same one train identically."""
        key = json.dumps([self.task, self.train_args(), self.train_seed, self.profile.name, self.profile.demos,
                          self.steps, self.profile.batch_size])
        # not the row label: two tables naming the same training differently share the run
        tok = next((a.split("=", 1)[1] for a in self.train_args() if a.startswith("--policy.tokenizer.type=")), "")
        kind = f"{self.config.policy_type}-{tok}" if tok else self.config.policy_type
        return f"{self.task}__{kind}__{hashlib.sha1(key.encode()).hexdigest()[:8]}__s{self.train_seed}"

    @property
    def run_id(self) -> str:
        # a search run may train exactly as a table's run does; its own id keeps its validation figures apart
        return self.training_id + ("" if self.eval_seeds == "test" else f"__{self.eval_seeds}")


def table_names() -> list[str]:
    return [*TABLES, *DERIVED_TABLES]


def plan(profile: Profile, tables: list[str], tasks: list[str] | None = None) -> list[Run]:
    """The runs the chosen tables need (each once), in table order; ``tasks`` narrows the tasks."""
    unknown = [t for t in tables if t not in TABLES and t not in DERIVED_TABLES]
    if unknown:
        raise ValueError(f"unknown tables {unknown}; choose from {table_names()}")
    bad_tasks = [t for t in tasks or () if t not in TASKS]
    if bad_tasks:
        raise ValueError(f"unknown tasks {bad_tasks}; choose from {sorted(TASKS)}")
    wanted = {DERIVED_TABLES.get(t, t) for t in tables}
    runs: dict[str, Run] = {}
    for name in TABLES:
        if name not in wanted:
            continue
        _, configs, table_tasks = TABLES[name]
        for task in table_tasks:
            if tasks and task not in tasks:
                continue
            eval_seeds, train_seeds = table_seeds(name, profile)
            for config in configs:
                for seed in train_seeds:
                    run = Run(config, task, seed, profile, eval_seeds)
                    runs.setdefault(run.run_id, run)
    return list(runs.values())
