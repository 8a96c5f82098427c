"""CPU latency of the icrt_histat policy against LeRobot's ACT, measured in the same run.

What is measured (all on the CPU, ``torch.get_num_threads()`` threads, printed with the machine):

1. ``select_action`` per step with the DEFAULT icrt_histat model config and state observations
   (``observation.state`` + ``observation.environment_state``), for prompts of 100 and 400 steps: after
   ``reset()`` + ``set_prompt()`` the first call (prompt encoding into the KV cache) is timed on its own,
   then N further calls, one per new observation; median and p90 per step. Only the prompt/context caps
   are raised from the defaults (``max_prompt_steps``, ``max_seq_len``) so that a 400-step prompt plus the
   N steps fit without truncation; the network is the default one.
2. Baseline: LeRobot's ``ACTPolicy`` with its default config and the same observation/action sizes,
   ``select_action`` with its action queue (one network call per ``n_action_steps``=100 steps), average
   (mean) per step over the same N steps -- and its median/p90 too.
3. One full training step (forward + backward + optimizer step + zero_grad, the policy's own param
   groups and AdamW preset) of icrt_histat for each of the seven tokenizers, on one fixed batch drawn by
   LeRobot's DataLoader from a synthetic state-only LeRobotDataset (the prompt-bank draw is part of the
   step). Tokenizers are timed round-robin so that drift hits all alike; samples/s = batch / median step.
   The HiST-AT / LipVQ-VAE ratio is paired: the two run back to back in each round (alternating order)
   and the target uses the median of the per-round ratios.

Targets: (1) <= 5 ms per step with a 100-step prompt; 400-step <= 1.5x the 100-step; (3) HiST-AT step
<= 1.05x the LipVQ-VAE step.

    python benchmarks/policy_latency.py            # full run
    python benchmarks/policy_latency.py --quick    # fewer repetitions (about a minute)

Writes ``results/policy_latency.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

from _machine import cpu_model  # benchmarks/_machine.py (the script's own folder is on sys.path)

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

logger = logging.getLogger("policy_latency")

STATE_DIM, ENV_DIM, ACTION_DIM = 8, 10, 7
TOKENIZERS = ("histat", "lipvq", "vq", "lfq", "fast", "bin", "mlp")
RESULTS = Path(__file__).resolve().parents[1] / "results" / "policy_latency.json"


# -- helpers ------------------------------------------------------------------------------------------
def machine_info() -> dict:
    cpu = cpu_model(platform.processor() or "unknown")
    import subprocess

    import lerobot

    try:  # which code was measured (the working tree may also have uncommitted edits: "dirty")
        repo = Path(__file__).resolve().parents[1]
        commit = subprocess.run(["git", "-C", str(repo), "describe", "--always", "--dirty"], capture_output=True,
                                text=True, timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        commit = "unknown"
    return {
        "git": commit,
        "cpu": cpu,
        "load_average_1_5_15min": list(os.getloadavg()),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "lerobot": lerobot.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
    }


def clock() -> tuple[float, float]:
    """(wall, CPU) seconds. CPU time (this process, all threads) is what the work itself cost; on a
    machine shared with other jobs the wall time also counts the time the scheduler gave them."""
    return time.perf_counter(), time.process_time()


def since(t0: tuple[float, float]) -> tuple[float, float]:
    w, c = clock()
    return w - t0[0], c - t0[1]


def summary_ms(times: list[tuple[float, float]]) -> dict:
    """median/p90/mean of wall time, and the same of CPU time (``cpu_*``), in ms."""
    a = np.asarray(times, dtype=np.float64).reshape(-1, 2) * 1e3
    out = {}
    for prefix, col in (("", a[:, 0]), ("cpu_", a[:, 1])):
        out |= {f"{prefix}median_ms": float(np.median(col)), f"{prefix}p90_ms": float(np.percentile(col, 90)),
                f"{prefix}mean_ms": float(col.mean())}
    out["n"] = int(a.shape[0])
    return out


def features():
    from lerobot.configs.types import FeatureType, PolicyFeature

    inputs = {
        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
        "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(ENV_DIM,)),
    }
    outputs = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))}
    return inputs, outputs


def unit_stats() -> dict:
    """mean 0 / std 1 / min -1 / max 1 statistics: the benchmark's observations are already standardised."""
    out = {}
    for key, dim in (("observation.state", STATE_DIM), ("observation.environment_state", ENV_DIM),
                     ("action", ACTION_DIM)):
        out[key] = {"mean": np.zeros(dim, np.float32), "std": np.ones(dim, np.float32),
                    "min": -np.ones(dim, np.float32), "max": np.ones(dim, np.float32)}
    return out


def observations(n: int, seed: int) -> list[dict]:
    g = torch.Generator().manual_seed(seed)
    return [{"observation.state": torch.randn(1, STATE_DIM, generator=g),
             "observation.environment_state": torch.randn(1, ENV_DIM, generator=g)} for _ in range(n)]


def time_select_action(policy, obs: list[dict]) -> list[tuple[float, float]]:
    times = []
    with torch.inference_mode():
        for o in obs:
            t0 = clock()
            policy.select_action(o)
            times.append(since(t0))
    return times


# -- 1. icrt_histat select_action -------------------------------------------------------------------
def icrt_policy(max_prompt: int, n_steps: int):
    import lerobot_policy_icrt_histat  # noqa: F401  (registers icrt_histat)
    from lerobot_histat.policies.icrt_histat import ICRTHistatConfig, ICRTHistatPolicy

    inputs, outputs = features()
    cfg = ICRTHistatConfig(device="cpu", max_prompt_steps=max_prompt,
                           max_seq_len=2 * (max_prompt + n_steps + 8))
    cfg.input_features, cfg.output_features = inputs, outputs
    return ICRTHistatPolicy(cfg, dataset_stats=unit_stats()).eval()


def bench_icrt_select(prompt_lens: tuple[int, ...], n_steps: int, repeats: int) -> dict:
    policy = icrt_policy(max(prompt_lens), n_steps)
    cfg = policy.config
    res = {"config": {k: getattr(cfg, k) for k in ("d_model", "n_layers", "n_heads", "chunk_size",
                                                  "n_action_steps", "temporal_ensemble_coeff", "max_seq_len")},
           "tokenizer": cfg.tokenizer.type}
    g = torch.Generator().manual_seed(0)
    for m in prompt_lens:
        prompt = {"states": torch.randn(m, STATE_DIM, generator=g), "env_states": torch.randn(m, ENV_DIM, generator=g),
                  "actions": torch.randn(m, ACTION_DIM, generator=g).clamp(-2, 2)}
        first, steps = [], []
        for r in tqdm(range(repeats), desc=f"icrt select_action, prompt {m}", leave=False):
            obs = observations(n_steps + 1, seed=r)
            policy.set_prompt(**prompt)  # also reset()s
            with torch.inference_mode():
                t0 = clock()
                policy.select_action(obs[0])  # encodes the prompt into the KV cache
                first.append(since(t0))
            steps += time_select_action(policy, obs[1:])
        res[f"prompt_{m}"] = {"first_call_incl_prompt_encoding": summary_ms(first), "per_step": summary_ms(steps)}
    return res


# -- 2. ACT baseline ---------------------------------------------------------------------------------
def bench_act(n_steps: int, repeats: int) -> dict:
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    inputs, outputs = features()
    cfg = ACTConfig(device="cpu")
    cfg.input_features, cfg.output_features = inputs, outputs
    policy = ACTPolicy(cfg).eval()
    steps = []
    for r in tqdm(range(repeats), desc="ACT select_action", leave=False):
        policy.reset()
        steps += time_select_action(policy, observations(n_steps, seed=r))
    return {"config": {"dim_model": cfg.dim_model, "chunk_size": cfg.chunk_size, "n_action_steps": cfg.n_action_steps},
            "per_step": summary_ms(steps)}


# -- 3. training step per tokenizer ------------------------------------------------------------------
def training_setup(tok: str, ds_root: Path, repo_id: str, batch_size: int):
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_policy_config, make_pre_post_processors

    import lerobot_policy_icrt_histat  # noqa: F401
    from lerobot_histat.tokenizers import TokenizerConfig

    meta = LeRobotDatasetMetadata(repo_id, root=ds_root)
    cfg = make_policy_config("icrt_histat", device="cpu", tokenizer=TokenizerConfig.get_choice_class(tok)())
    policy = make_policy(cfg, ds_meta=meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    ds = LeRobotDataset(repo_id, root=ds_root, delta_timestamps=resolve_delta_timestamps(cfg, meta))
    loader = torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=True,
                                         generator=torch.Generator().manual_seed(0))
    batch = pre(next(iter(loader)))
    optimizer = cfg.get_optimizer_preset().build(policy.get_optim_params())
    policy.train()
    return policy, optimizer, batch, cfg.get_optimizer_preset().grad_clip_norm


def train_step(policy, optimizer, batch, clip: float) -> tuple[float, float]:
    t0 = clock()
    loss, _ = policy.forward(batch)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(policy.parameters(), clip)
    optimizer.step()
    optimizer.zero_grad()
    return since(t0)


def bench_training(batch_size: int, rounds: int, steps_per_round: int, warmup: int) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from synthetic_data import write_synthetic_dataset

    repo_id = "local/bench_policy_latency"
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "ds"
        write_synthetic_dataset(root, repo_id, n_tasks=4, episodes_per_task=4, episode_len=60,
                                state_dim=STATE_DIM, action_dim=ACTION_DIM, camera=None, env_state_dim=ENV_DIM,
                                fps=10, seed=0)
        setups = {}
        for tok in tqdm(TOKENIZERS, desc="building policies", leave=False):
            setups[tok] = training_setup(tok, root, repo_id, batch_size)
            for _ in range(warmup):
                train_step(*setups[tok])
        times: dict[str, list[tuple[float, float]]] = {t: [] for t in TOKENIZERS}
        # Paired HiST-AT / LipVQ-VAE measurement: within each round the two run back to back (order
        # alternating between rounds), so a burst of load from other processes hits both; the target uses
        # the median of the per-round ratios.
        pair_ratios: list[tuple[float, float]] = []
        for r in tqdm(range(rounds), desc="training steps (round-robin)", leave=False):
            order = list(TOKENIZERS) if r % 2 == 0 else list(reversed(TOKENIZERS))
            order.remove("lipvq")
            order.insert(order.index("histat") + (1 if r % 2 == 0 else 0), "lipvq")
            per_round = {}
            for tok in order:
                per_round[tok] = [train_step(*setups[tok]) for _ in range(steps_per_round)]
                times[tok] += per_round[tok]
            h, l_ = np.median(per_round["histat"], axis=0), np.median(per_round["lipvq"], axis=0)
            pair_ratios.append((float(h[0] / l_[0]), float(h[1] / l_[1])))
        prompt_steps = float(setups["histat"][0].forward(setups["histat"][2])[1].get("prompt_steps", float("nan")))
    pr = np.asarray(pair_ratios)
    out = {"batch_size": batch_size, "prompt_steps": prompt_steps, "rounds": rounds,
           "steps_per_round": steps_per_round, "per_tokenizer": {},
           "histat_over_lipvq_paired": {"median": float(np.median(pr[:, 0])),
                                        "iqr": [float(np.percentile(pr[:, 0], 25)), float(np.percentile(pr[:, 0], 75))],
                                        "cpu_median": float(np.median(pr[:, 1])), "per_round": pair_ratios}}
    for tok in TOKENIZERS:
        s = summary_ms(times[tok])
        s["samples_per_s"] = batch_size / (s["median_ms"] / 1e3)
        out["per_tokenizer"][tok] = s
    return out


# -- report ------------------------------------------------------------------------------------------
def evaluate_targets(act: dict, icrt: dict, train: dict) -> dict:
    """The three targets, on wall time (``met``) and on CPU time (``met_cpu``, robust to other jobs)."""
    p100, p400 = icrt["prompt_100"]["per_step"], icrt["prompt_400"]["per_step"]
    tok = train["per_tokenizer"]
    out = {"select_action_100_prompt_le_5ms": {"target": 5.0}, "prompt_400_vs_100_le_1.5x": {"target": 1.5},
           "train_step_histat_vs_lipvq_le_1.05x": {"target": 1.05}}
    for prefix, suffix in (("", ""), ("cpu_", "_cpu")):
        m = f"{prefix}median_ms"
        r400 = p400[m] / p100[m]
        paired = train["histat_over_lipvq_paired"]
        rtrain = paired["median"] if prefix == "" else paired["cpu_median"]
        out["select_action_100_prompt_le_5ms"].update({f"value_ms{suffix}": p100[m], f"met{suffix}": p100[m] <= 5.0})
        out["prompt_400_vs_100_le_1.5x"].update({f"ratio{suffix}": r400, f"met{suffix}": r400 <= 1.5})
        out["train_step_histat_vs_lipvq_le_1.05x"].update({f"ratio{suffix}": rtrain, f"met{suffix}": rtrain <= 1.05})
    return out


def print_report(act: dict, icrt: dict, train: dict, targets: dict) -> None:
    a = act["per_step"]
    print("\nselect_action per step (ms)          wall: median    p90   mean | CPU: median    p90   mean | mean vs ACT")
    print(f"  ACT (default, action queue)          {a['median_ms']:8.3f} {a['p90_ms']:6.2f} {a['mean_ms']:6.2f} |"
          f"  {a['cpu_median_ms']:8.3f} {a['cpu_p90_ms']:6.2f} {a['cpu_mean_ms']:6.2f} |   1.00x")
    for m in (100, 400):
        s, f = icrt[f"prompt_{m}"]["per_step"], icrt[f"prompt_{m}"]["first_call_incl_prompt_encoding"]
        print(f"  icrt_histat, {m:3d}-step prompt         {s['median_ms']:8.3f} {s['p90_ms']:6.2f} {s['mean_ms']:6.2f} |"
              f"  {s['cpu_median_ms']:8.3f} {s['cpu_p90_ms']:6.2f} {s['cpu_mean_ms']:6.2f} |"
              f" {s['mean_ms'] / a['mean_ms']:6.2f}x  (prompt encoding + 1st step: {f['median_ms']:.1f} ms wall)")
    tok = train["per_tokenizer"]
    print(f"\ntraining step (fwd+bwd+AdamW), batch {train['batch_size']}, prompt {train['prompt_steps']:.0f} steps")
    print("  tokenizer   wall median ms   p90   samples/s  vs lipvq | CPU median ms  vs lipvq")
    for t in TOKENIZERS:
        s = tok[t]
        print(f"  {t:8s}   {s['median_ms']:13.1f} {s['p90_ms']:7.1f} {s['samples_per_s']:9.1f}"
              f"   {s['median_ms'] / tok['lipvq']['median_ms']:6.3f}x | {s['cpu_median_ms']:13.1f}"
              f"   {s['cpu_median_ms'] / tok['lipvq']['cpu_median_ms']:6.3f}x")
    pr = train["histat_over_lipvq_paired"]
    print(f"  HiST-AT / LipVQ-VAE, paired per round: median {pr['median']:.3f}x (IQR {pr['iqr'][0]:.3f}-"
          f"{pr['iqr'][1]:.3f}, {len(pr['per_round'])} rounds); CPU time {pr['cpu_median']:.3f}x")
    print("\ntargets                                     wall                 CPU time")
    for name, t in targets.items():
        key = "value_ms" if "value_ms" in t else "ratio"
        print(f"  {name:38s} {t[key]:8.3f} {'MET' if t['met'] else 'NOT MET':8s}  {t[key + '_cpu']:8.3f} "
              f"{'MET' if t['met_cpu'] else 'NOT MET':8s} (target {t['target']})")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (about a minute)")
    ap.add_argument("--steps", type=int, default=None, help="select_action steps timed per rollout")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch intra-op threads (default 1: batch-1 control is latency-bound, and 2 threads stall "
                         "when other processes share the cores)")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    import datasets as hf_datasets

    hf_datasets.disable_progress_bars()  # the synthetic dataset writer's per-episode "Map" bars

    n_steps = args.steps or (50 if args.quick else 100)
    repeats = 2 if args.quick else 5
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    info = machine_info()
    print(f"machine: {info['cpu']} | {info['cpu_count']} cores, torch threads {info['torch_threads']} | "
          f"torch {info['torch']} | lerobot {info['lerobot']} | load avg {info['load_average_1_5_15min']}")

    act = bench_act(n_steps, repeats)
    icrt = bench_icrt_select((100, 400), n_steps, repeats)
    train = bench_training(batch_size=8, rounds=3 if args.quick else 10, steps_per_round=2 if args.quick else 3,
                           warmup=1 if args.quick else 2)

    targets = evaluate_targets(act, icrt, train)
    print_report(act, icrt, train, targets)
    result = {"machine": info, "command": " ".join([Path(sys.argv[0]).name, *(argv or sys.argv[1:])]),
              "quick": args.quick, "select_action_steps": n_steps, "repeats": repeats,
              "load_average_at_end": list(os.getloadavg()),
              "act_baseline": act, "icrt_histat_select_action": icrt, "training_step": train, "targets": targets}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2, default=float))
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
