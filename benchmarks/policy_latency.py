"""CPU latency of icrt_histat's ``select_action`` against LeRobot's ACT, measured in the same run.

What is measured (on the CPU, ``--threads`` torch threads, default 1; printed with the machine):

1. LeRobot ``ACTPolicy``, default config (chunk 100, a queue of ``n_action_steps`` = 100: one network call
   per 100 steps, so the median step is a queue pop), with the same observation/action sizes.
2. LeRobot ACT doing what icrt_histat does by default: a network call every step (``chunk_size=16``,
   ``n_action_steps=1``, ``temporal_ensemble_coeff=0.01``).
3. ``icrt_histat`` with its DEFAULT model and inference settings, state observations, prompts of 100 and
   400 steps handed in through the pre-processor (``use_prompts``): the first call after ``reset()`` (which
   encodes the prompt into the KV cache) is timed on its own, then N further calls, one per new
   observation. Only the prompt/context caps are raised (``max_prompt_steps``, ``max_seq_len``) so that a
   400-step prompt fits; the network is the default one. Observations are pre-processed outside the timed
   region for both policies (the pre-processor's cost is the same kind for both).
4. One training step (forward + backward + AdamW) of icrt_histat per tokenizer on a fixed pre-processed
   batch; the HiST-AT / LipVQ-VAE ratio is paired per round (alternating order).

Targets: (3) median step with a 100-step prompt <= 1.5x ACT's queue-pop median (1) of the same run;
400-step prompt <= 1.5x the 100-step one; (4) HiST-AT step <= 1.05x the LipVQ-VAE step.

    python benchmarks/policy_latency.py            # full run
    python benchmarks/policy_latency.py --quick    # fewer repetitions

Writes ``results/policy_latency.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from lerobot_histat.bench.machine import cpu_model

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

STATE_DIM, ENV_DIM, ACTION_DIM = 8, 10, 7
TOKENIZERS = ("histat", "lipvq", "vq", "lfq", "fast", "bin", "mlp")
RESULTS = REPO / "results" / "policy_latency.json"


def machine_info() -> dict:
    import lerobot

    try:
        commit = subprocess.run(["git", "-C", str(REPO), "describe", "--always", "--dirty"], capture_output=True,
                                text=True, timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        commit = "unknown"
    return {"git": commit, "cpu": cpu_model(platform.processor() or "unknown"),
            "load_average_1_5_15min": list(os.getloadavg()), "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(), "torch": torch.__version__, "lerobot": lerobot.__version__,
            "python": platform.python_version()}


def summary_ms(times: list[float]) -> dict:
    a = np.asarray(times, dtype=np.float64) * 1e3
    return {"median_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90)), "mean_ms": float(a.mean()),
            "n": int(a.size)}


def dataset(root: Path, episode_len: int):
    from lerobot_histat.datasets.synthetic import write_synthetic_dataset

    return write_synthetic_dataset(root, f"local/latency_{episode_len}", n_tasks=1, episodes_per_task=2,
                                   episode_len=episode_len, state_dim=STATE_DIM, action_dim=ACTION_DIM, camera=None,
                                   env_state_dim=ENV_DIM, fps=10, seed=0)


def observations(ds, n: int) -> list[dict]:
    """Raw observations (as lerobot-eval hands them to the pre-processor) of the dataset's frames."""
    out = []
    for i in range(n):
        f = ds[i % len(ds)]
        out.append({**{k: v[None] for k, v in f.items() if k.startswith("observation.")}, "task": [f["task"]]})
    return out


def time_steps(policy, batches: list[dict]) -> list[float]:
    times = []
    with torch.inference_mode():
        for b in batches:
            t0 = time.perf_counter()
            policy.select_action(b)
            times.append(time.perf_counter() - t0)
    return times


# -- 1./2. ACT ---------------------------------------------------------------------------------------
def bench_act(ds, n_steps: int, repeats: int, **overrides) -> dict:
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.utils.feature_utils import dataset_to_policy_features
    from lerobot.configs.types import FeatureType

    cfg = ACTConfig(device="cpu", **overrides)
    feats = dataset_to_policy_features(ds.meta.features)
    cfg.output_features = {k: f for k, f in feats.items() if f.type is FeatureType.ACTION}
    cfg.input_features = {k: f for k, f in feats.items() if f.type is not FeatureType.ACTION}
    policy = ACTPolicy(cfg).eval()
    pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    batches = [pre(o) for o in observations(ds, n_steps)]
    steps = []
    for _ in tqdm(range(repeats), desc=f"ACT {overrides or 'default'}", leave=False):
        policy.reset()
        steps += time_steps(policy, batches)
    return {"config": {"chunk_size": cfg.chunk_size, "n_action_steps": cfg.n_action_steps,
                       "temporal_ensemble_coeff": cfg.temporal_ensemble_coeff, "dim_model": cfg.dim_model},
            "per_step": summary_ms(steps)}


# -- 3. icrt_histat select_action ---------------------------------------------------------------------
def bench_icrt_select(tmp: Path, prompt_lens: tuple[int, ...], n_steps: int, repeats: int) -> dict:
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    import lerobot_policy_icrt_histat  # noqa: F401
    from lerobot_histat.policies.icrt_histat import ICRTHistatConfig, use_prompts

    res = {}
    for m in prompt_lens:
        ds = dataset(tmp / f"p{m}", m)
        cfg = ICRTHistatConfig(device="cpu", max_prompt_steps=m, max_seq_len=2 * (m + 64))
        policy = make_policy(cfg, ds_meta=ds.meta).eval()
        pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
        use_prompts(pre, dataset=ds, episodes=[0])
        batches = [pre(o) for o in observations(ds, n_steps + 1)]
        first, steps = [], []
        for _ in tqdm(range(repeats), desc=f"icrt_histat select_action, prompt {m}", leave=False):
            policy.reset()
            with torch.inference_mode():
                t0 = time.perf_counter()
                policy.select_action(batches[0])  # chooses the prompt and encodes it into the KV cache
                first.append(time.perf_counter() - t0)
            steps += time_steps(policy, batches[1:])
        res[f"prompt_{m}"] = {"first_call_incl_prompt_encoding": summary_ms(first), "per_step": summary_ms(steps)}
        res["config"] = {k: getattr(cfg, k) for k in ("d_model", "n_layers", "n_heads", "chunk_size", "n_query_steps",
                                                     "n_action_steps", "temporal_ensemble_coeff")}
        res["tokenizer"] = cfg.tokenizer.type
    return res


# -- 4. training step per tokenizer ------------------------------------------------------------------
def bench_training(tmp: Path, batch_size: int, rounds: int, steps_per_round: int) -> dict:
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_policy_config, make_pre_post_processors

    from lerobot_histat.tokenizers import TokenizerConfig

    ds = dataset(tmp / "train", 60)
    setups = {}
    for tok in tqdm(TOKENIZERS, desc="building policies", leave=False):
        cfg = make_policy_config("icrt_histat", device="cpu", tokenizer=TokenizerConfig.get_choice_class(tok)())
        policy = make_policy(cfg, ds_meta=ds.meta)
        pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
        wds = LeRobotDataset(ds.repo_id, root=ds.root, delta_timestamps=resolve_delta_timestamps(cfg, ds.meta))
        loader = torch.utils.data.DataLoader(wds, batch_size=batch_size, shuffle=True,
                                             generator=torch.Generator().manual_seed(0))
        setups[tok] = (policy.train(), cfg.get_optimizer_preset().build(policy.get_optim_params()),
                       pre(next(iter(loader))))
        step(*setups[tok])

    times: dict[str, list[float]] = {t: [] for t in TOKENIZERS}
    ratios = []
    for r in tqdm(range(rounds), desc="training steps (round-robin)", leave=False):
        order = list(TOKENIZERS) if r % 2 == 0 else list(reversed(TOKENIZERS))
        per = {}
        for tok in order:
            per[tok] = [step(*setups[tok]) for _ in range(steps_per_round)]
            times[tok] += per[tok]
        ratios.append(float(np.median(per["histat"]) / np.median(per["lipvq"])))
    out = {"batch_size": batch_size, "per_tokenizer": {},
           "histat_over_lipvq_paired": {"median": float(np.median(ratios)), "per_round": ratios}}
    for tok in TOKENIZERS:
        s = summary_ms(times[tok])
        s["samples_per_s"] = batch_size / (s["median_ms"] / 1e3)
        out["per_tokenizer"][tok] = s
    return out


def step(policy, optimizer, batch) -> float:
    t0 = time.perf_counter()
    loss, _ = policy.forward(batch)
    loss.backward()
    optimizer.step()
    optimizer.zero_grad()
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    import datasets as hf_datasets

    hf_datasets.disable_progress_bars()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    n_steps, repeats = (50, 2) if args.quick else (100, 5)
    info = machine_info()
    print(f"machine: {info['cpu']} | {info['cpu_count']} cores, torch threads {info['torch_threads']} | "
          f"torch {info['torch']} | lerobot {info['lerobot']} | load avg {info['load_average_1_5_15min']}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        act_ds = dataset(tmp / "act", 120)
        act_queue = bench_act(act_ds, n_steps, repeats)
        act_ens = bench_act(act_ds, n_steps, repeats, chunk_size=16, n_action_steps=1, temporal_ensemble_coeff=0.01)
        icrt = bench_icrt_select(tmp, (100, 400), n_steps, repeats)
        train = bench_training(tmp, batch_size=8, rounds=3 if args.quick else 10, steps_per_round=2 if args.quick else 3)

    q, e = act_queue["per_step"]["median_ms"], act_ens["per_step"]["median_ms"]
    p100, p400 = icrt["prompt_100"]["per_step"]["median_ms"], icrt["prompt_400"]["per_step"]["median_ms"]
    ratio = train["histat_over_lipvq_paired"]["median"]
    targets = {
        "select_action_100_prompt_le_1.5x_act_queue_pop": {"value_ms": p100, "act_queue_ms": q,
                                                           "ratio": p100 / q, "met": p100 <= 1.5 * q},
        "prompt_400_vs_100_le_1.5x": {"ratio": p400 / p100, "met": p400 <= 1.5 * p100},
        "train_step_histat_vs_lipvq_le_1.05x": {"ratio": ratio, "met": ratio <= 1.05},
    }
    print("\nselect_action per step (ms)                      median     p90    mean   vs ACT queue pop")
    for name, r in (("ACT default (queue of 100: a pop)", act_queue), ("ACT chunk 16, ensemble (net every step)", act_ens)):
        s = r["per_step"]
        print(f"  {name:44s} {s['median_ms']:7.3f} {s['p90_ms']:7.3f} {s['mean_ms']:7.3f}   {s['median_ms'] / q:5.2f}x")
    for m in (100, 400):
        s, f = icrt[f"prompt_{m}"]["per_step"], icrt[f"prompt_{m}"]["first_call_incl_prompt_encoding"]
        print(f"  icrt_histat default, {m:3d}-step prompt           {s['median_ms']:7.3f} {s['p90_ms']:7.3f} "
              f"{s['mean_ms']:7.3f}   {s['median_ms'] / q:5.2f}x  (prompt encoding + first step {f['median_ms']:.1f} ms)")
    print(f"  (ACT with a network call every step: {e / p100:.1f}x icrt_histat's step)")
    tok = train["per_tokenizer"]
    print(f"\ntraining step (fwd+bwd+AdamW), batch {train['batch_size']}")
    for t in TOKENIZERS:
        s = tok[t]
        print(f"  {t:8s} {s['median_ms']:8.1f} ms  {s['samples_per_s']:7.1f} samples/s  {s['median_ms'] / tok['lipvq']['median_ms']:5.3f}x lipvq")
    print("\ntargets")
    for name, t in targets.items():
        print(f"  {name:48s} {t['ratio']:6.3f}  {'MET' if t['met'] else 'NOT MET'}")
    result = {"machine": info, "command": " ".join(["benchmarks/policy_latency.py", *(argv or sys.argv[1:])]),
              "load_average_at_end": list(os.getloadavg()), "act_queue": act_queue, "act_ensemble_every_step": act_ens,
              "icrt_histat_select_action": icrt, "training_step": train, "targets": targets}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2, default=float))
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
