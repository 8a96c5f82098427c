"""Two CPU processes train icrt_histat: ``ACCELERATE_USE_CPU=1 torchrun --nproc_per_node 2 lerobot-train``.

(``accelerate launch --cpu --num_processes 2`` silently runs ONE process on this machine kind; torchrun
starts two and accelerate picks the process group up from its environment.)

torchrun runs a 10-line launcher instead of the ``lerobot-train`` console script: it records, per
rank, the prompt bank's seed/rank/RNG state and every prompt draw into JSON lines, then calls the very
same ``lerobot.scripts.lerobot_train.main`` the console script calls. Checks:

- the log says "Effective batch size: 2 x 2 = 4" (two processes, batch 2 each);
- the checkpoint loads with ``ICRTHistatPolicy.from_pretrained(strict=True)`` plus its processors;
- both ranks sampled prompts, from RNG streams that differ (same seed, different rank), and the two
  ranks' prompt draws differ;
- dead-code re-seeding (each rank draws replacement codes from its own batch) leaves the two ranks'
  codebooks identical after every maintenance step (rank 0's codebook is broadcast).
"""

from __future__ import annotations

import json
import socket
import textwrap
import pytest

from _integration_common import DATASET_KW, TORCHRUN, cli_args, last_checkpoint, run_logged, subprocess_env

TRAIN_REPO = "local/it_ddp"

_LAUNCHER = textwrap.dedent(
    '''
    """lerobot-train with a recorder on the prompt bank (what each rank samples)."""
    import json, os, sys

    from lerobot_histat.datasets import prompt_bank as pb

    _LOG = os.path.join(os.environ["HISTAT_PROMPT_LOG_DIR"], f"rank{os.environ.get('RANK', '0')}.jsonl")
    _init, _sample = pb.PromptBank.__init__, pb.PromptBank.sample_shared


    def _write(rec):
        with open(_LOG, "a") as f:
            f.write(json.dumps(rec) + "\\n")


    def __init__(self, *args, **kwargs):
        _init(self, *args, **kwargs)
        _write({"event": "init", "seed": int(self.seed), "rank": int(self.rank),
                "rng_state": str(self.rng.bit_generator.state["state"])})


    def sample_shared(self, query_episodes, task_indices, queries_per_prompt):
        episodes, index = _sample(self, query_episodes, task_indices, queries_per_prompt)
        _write({"event": "sample", "rank": int(self.rank), "query": [int(q) for q in query_episodes],
                "prompt": [int(episodes[i]) for i in index]})
        return episodes, index


    pb.PromptBank.__init__, pb.PromptBank.sample_shared = __init__, sample_shared

    from lerobot_histat.tokenizers import quantize as qz

    _maintain = qz.VectorQuantizer._maintain


    def _maintain_recorded(self, x, weights):
        dead_before = int((self.ema_usage >= 0).all() and (self.ema_usage < self.dead_code_threshold
                                                          / self.n_codes).sum())
        _maintain(self, x, weights)
        _write({"event": "codebook", "n_codes": self.n_codes, "dead_before": dead_before,
                "checksum": float(self.codebook.double().sum())})


    qz.VectorQuantizer._maintain = _maintain_recorded

    from lerobot.scripts.lerobot_train import main

    sys.exit(main())
    '''
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    from lerobot_histat.datasets.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("ddp_data") / "ds"
    # State only: the camera path is covered by test_lerobot_train_e2e.py; here it would only add
    # ResNet time.
    write_synthetic_dataset(root, TRAIN_REPO, **dict(DATASET_KW, camera=None), seed=0)
    return root


def test_torchrun_two_cpu_processes(tmp_path, dataset_root):
    launcher = tmp_path / "lerobot_train_recorded.py"
    launcher.write_text(_LAUNCHER)
    prompt_logs = tmp_path / "prompts"
    prompt_logs.mkdir()
    out = tmp_path / "train_out"
    cmd = [str(TORCHRUN), "--nproc_per_node", "2", "--master_addr", "127.0.0.1", "--master_port",
           str(_free_port()), str(launcher), *cli_args(dataset_root, TRAIN_REPO, out, "histat"),
           # fast EMA decay: unused codes count as dead after ~2 calls, so re-seeding happens in 3 steps
           "--policy.tokenizer.ema_decay=0.3"]
    env = subprocess_env(ACCELERATE_USE_CPU="1", OMP_NUM_THREADS="1", HISTAT_PROMPT_LOG_DIR=str(prompt_logs))
    log = run_logged(cmd, tmp_path / "torchrun.log", timeout=600, env=env)

    assert "Effective batch size: 2 x 2 = 4" in log, log[-4000:]

    # --- the checkpoint is the same kind a single process writes ----------------------------------
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_histat.policies.icrt_histat import ICRTHistatPolicy

    ckpt = last_checkpoint(out)
    policy = ICRTHistatPolicy.from_pretrained(ckpt, strict=True)
    assert policy.config.tokenizer.type == "histat"
    make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    assert json.loads((ckpt.parent / "training_state" / "training_step.json").read_text())["step"] == 3

    # --- prompts: one stream per rank -------------------------------------------------------------
    recs = {r: [json.loads(ln) for ln in (prompt_logs / f"rank{r}.jsonl").read_text().splitlines()]
            for r in (0, 1)}
    inits = {r: [x for x in recs[r] if x["event"] == "init"] for r in recs}
    draws = {r: [x for x in recs[r] if x["event"] == "sample"] for r in recs}
    for r in (0, 1):
        assert inits[r] and all(x["rank"] == r for x in inits[r]), f"rank {r} bank: {inits[r]}"
        assert len(draws[r]) >= 3, f"rank {r} drew {len(draws[r])} prompt batches in 3 steps"
        # Prompts come from another episode of the query's task (3 episodes per task in this dataset).
        for d in draws[r]:
            assert all(p != q for p, q in zip(d["prompt"], d["query"])), d
    assert inits[0][0]["seed"] == inits[1][0]["seed"]
    assert inits[0][0]["rng_state"] != inits[1][0]["rng_state"], "both ranks share one prompt RNG stream"
    assert [d["prompt"] for d in draws[0]] != [d["prompt"] for d in draws[1]]

    # --- codebooks: re-seeding from rank-local batches must not make the ranks' codebooks drift -----
    books = {r: [x for x in recs[r] if x["event"] == "codebook"] for r in recs}
    assert books[0] and len(books[0]) == len(books[1]), (len(books[0]), len(books[1]))
    assert sum(x["dead_before"] for x in books[0]) > 0, "no dead code was re-seeded; the check is vacuous"
    for a, b in zip(books[0], books[1]):
        assert a["n_codes"] == b["n_codes"] and a["checksum"] == b["checksum"], (a, b)
