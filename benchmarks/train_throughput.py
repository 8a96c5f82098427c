"""Training throughput of icrt_histat (and LeRobot's ACT on the same data), against the machine's matmul rate.

Measured in one run, on the CPU (or ``--device cuda``):

1. **The machine's matmul rate**: fp32 GEMMs (4096^2 and the shapes of the decoder's layers at the demo
   size), with the same thread count as the training runs, and bf16 (AMX / tensor cores): the demo
   trains in float32 on a CPU and under bf16 autocast on a GPU; autocast rows (added on a GPU and on a
   CPU with native bf16) are compared with the bf16 rate.
2. **Bare model step** (forward + backward + grad clip + AdamW, no data loading) of ``icrt_histat`` at the
   demo's settings (``configs/icrt_histat_cpu.args`` + the model options of ``examples/demo.sh``), with
   state observations and with one 64x64 camera, on batches made by the real pre-processor from a recorded
   ManiSkill PickCube dataset. FLOPs per sample are counted by ``torch.utils.flop_counter`` from the shapes
   of every matmul, convolution and attention call of one step (forward + backward; padded tokens
   included, since they are computed); achieved GFLOP/s and the fraction of the fp32 matmul rate follow.
   The same for LeRobot's ACT (state and camera) with the same batch and chunk size.
3. **The real ``lerobot-train`` loop** (subprocess; LeRobot's DataLoader with ``--num_workers`` workers,
   pre-processor, optimizer, logging): samples/s from LeRobot's own log (``smp/s`` = batch / (update +
   data time)), for the same four configurations. LeRobot's data-loading time per sample is reported
   separately (``data_s``) -- that part is LeRobot's ``LeRobotDataset.__getitem__``.

``--baseline-samples-per-s`` (default 20, the issue's measurement of the previous release on this machine
kind: ``updt_s`` 0.74-0.81 s per batch of 16) gives the speed-up column.

    python benchmarks/train_throughput.py            # full run (~20 min on 2 cores)
    python benchmarks/train_throughput.py --quick    # fewer steps

Writes ``results/train_throughput.json`` and ``results/train_throughput.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

from lerobot_histat import compat
from lerobot_histat.bench.machine import cpu_features, cpu_model, native_bf16

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
RESULTS = REPO / "results"
DATA = REPO / "outputs" / "bench_data"


def demo_policy_args() -> list[str]:
    """The demo's icrt_histat options: configs/icrt_histat_cpu.args minus run bookkeeping."""
    args = []
    for line in (REPO / "configs" / "icrt_histat_cpu.args").read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#") and line.startswith("--policy."):
            args.append(line)
    return args


def batch_size_of_demo() -> int:
    for line in (REPO / "configs" / "icrt_histat_cpu.args").read_text().splitlines():
        if line.startswith("--batch_size="):
            return int(line.split("=", 1)[1])
    return 16


def record(name: str, camera: bool, episodes: int) -> tuple[Path, str]:
    root, repo_id = DATA / name, f"local/{name}"
    if not (root / "meta" / "info.json").is_file():
        cmd = [str(BIN / "lerobot-histat-record"), "--env.type=maniskill", "--env.task=PickCube-v1",
               f"--num_episodes={episodes}", f"--root={root}", f"--repo_id={repo_id}", "--seed=0"]
        cmd += (["--env.obs_type=pixels_agent_pos", "--env.camera_names=[base_camera]",
                 "--env.observation_height=64", "--env.observation_width=64"] if camera else ["--env.obs_type=state"])
        print(f"recording {episodes} PickCube demonstrations -> {root}", flush=True)
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return root, repo_id


# -- 1. matmul rate -----------------------------------------------------------------------------------
def gemm_rate(m: int, k: int, n: int, dtype, device: str, seconds: float = 1.0) -> float:
    a = torch.randn(m, k, dtype=dtype, device=device)
    b = torch.randn(k, n, dtype=dtype, device=device)
    for _ in range(3):
        a @ b
    reps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a @ b
        reps += 1
    if device == "cuda":
        torch.cuda.synchronize()
    return 2 * m * k * n * reps / (time.perf_counter() - t0) / 1e9


def native_dtypes(device: str) -> list:
    """The dtypes worth timing: fp32 always, bf16 only where the hardware multiplies it (a GPU, or a CPU with
    AMX / AVX512-BF16). Elsewhere bf16 GEMMs are emulated: a 4096^3 one took more than 10 minutes on an AMD
    EPYC with AVX2 only, and would measure the emulation, not the machine."""
    return [torch.float32, torch.bfloat16] if device != "cpu" or native_bf16() else [torch.float32]


def matmul_rates(device: str, d_model: int, tokens: int) -> dict:
    out = {}
    for dtype in native_dtypes(device):
        name = str(dtype).split(".")[-1]
        out[name] = {
            "square_4096": gemm_rate(4096, 4096, 4096, dtype, device, 2.0),
            "decoder_qkv": gemm_rate(tokens, d_model, 3 * d_model, dtype, device),
            "decoder_ffn": gemm_rate(tokens, d_model, 2 * 64 * -(-8 * d_model // 192), dtype, device),
        }
        out[name]["best"] = max(out[name].values())
    return out


# -- 2. bare model step -------------------------------------------------------------------------------
def build(policy_type: str, root: Path, repo_id: str, extra: list[str], device: str):
    import draccus
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    import lerobot_policy_icrt_histat  # noqa: F401  (registers icrt_histat)

    meta = LeRobotDatasetMetadata(repo_id, root=root)
    args = [a.replace("--policy.", "--", 1) for a in extra if a.startswith("--policy.") and "type=" not in a[:15]]
    cfg_cls = PreTrainedConfig.get_choice_class(policy_type)
    cfg = draccus.parse(config_class=cfg_cls, args=[a for a in args if not a.startswith(("--push_to_hub",))])
    cfg.device = device
    policy = make_policy(cfg, ds_meta=meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    ds = LeRobotDataset(repo_id, root=root, delta_timestamps=resolve_delta_timestamps(cfg, meta))
    return cfg, policy, pre, ds


def batches(ds, pre, batch_size: int, n: int, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        items = [ds[int(i)] for i in rng.integers(0, len(ds), batch_size)]
        out.append(pre(torch.utils.data.default_collate(items)))
    return out


def bare_step(cfg, policy, pre, ds, batch_size: int, steps: int, device: str, amp: bool = False) -> dict:
    import contextlib

    from torch.utils.flop_counter import FlopCounterMode

    bs = batches(ds, pre, batch_size, 4)
    optimizer = cfg.get_optimizer_preset().build(policy.get_optim_params())
    clip = cfg.get_optimizer_preset().grad_clip_norm
    policy.train()

    def step(b):
        # As lerobot-train's --policy.use_amp does (accelerate's autocast, bf16 on a CPU).
        ctx = torch.autocast(device.split(":")[0], dtype=torch.bfloat16) if amp else contextlib.nullcontext()
        with ctx:
            loss, _ = policy.forward(b)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), clip)
        optimizer.step()
        optimizer.zero_grad()

    for b in bs[:2]:
        step(b)
    with FlopCounterMode(display=False) as fc:
        step(bs[0])
    flops = fc.get_total_flops()
    times = []
    for i in range(steps):
        if device == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        step(bs[i % len(bs)])
        if device == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    med = float(np.median(times))
    return {"step_s_median": med, "step_s_p90": float(np.percentile(times, 90)), "samples_per_s": batch_size / med,
            "flops_per_sample": flops / batch_size, "achieved_gflops": flops / med / 1e9}


# -- 3. the lerobot-train loop --------------------------------------------------------------------------
def lerobot_train(policy_args: list[str], root: Path, repo_id: str, batch_size: int, steps: int,
                  workers: int, device: str, out: Path, threads: int) -> dict:
    log_freq = max(1, steps // 4)
    cmd = [str(BIN / "lerobot-train"), *policy_args, f"--policy.device={device}", "--policy.push_to_hub=false",
           "--wandb.enable=false", f"--dataset.repo_id={repo_id}", f"--dataset.root={root}",
           f"--batch_size={batch_size}", f"--steps={steps}", f"--log_freq={log_freq}", f"--save_freq={10 * steps}",
           "--save_checkpoint=false", f"--num_workers={workers}", f"--output_dir={out}", "--job_name=throughput"]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), WANDB_MODE="disabled", HF_HUB_OFFLINE="1")
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"lerobot-train failed:\n{' '.join(cmd)}\n{proc.stderr[-3000:]}{proc.stdout[-2000:]}")
    rows = compat.train_log_windows(proc.stdout + proc.stderr)
    if not rows:
        raise RuntimeError(f"no training log lines in lerobot-train's output:\n{proc.stdout[-2000:]}")
    # The first window includes start-up (workers spawning, first batches): use the later ones.
    later = rows[1:] if len(rows) > 1 else rows
    updt = float(np.mean([r["updt_s"] for r in later]))
    data = float(np.mean([r["data_s"] for r in later]))
    return {"command": " ".join(cmd), "wall_s": wall, "updt_s": updt, "data_s": data,
            "samples_per_s": batch_size / (updt + data), "log_windows": len(rows)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=os.cpu_count(), help="torch threads (default: all cores)")
    ap.add_argument("--workers", type=int, default=2, help="lerobot-train --num_workers")
    ap.add_argument("--baseline-samples-per-s", type=float, default=20.0)
    ap.add_argument("--skip-lerobot-train", action="store_true")
    ap.add_argument("--out", type=Path, default=RESULTS / "train_throughput.json")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    steps = 8 if args.quick else 30
    train_steps = 60 if args.quick else 200

    state = record("pickcube_state60", camera=False, episodes=60)
    camera = record("pickcube_cam30", camera=True, episodes=30)
    policy_args = demo_policy_args()
    bs = batch_size_of_demo()
    chunk = next((int(a.split("=")[1]) for a in policy_args if a.startswith("--policy.chunk_size=")), 16)
    # No ImageNet weights for ACT's ResNet: they would be downloaded, and nothing is fetched here.
    act_args = ["--policy.type=act", f"--policy.chunk_size={chunk}", f"--policy.n_action_steps={chunk}",
                "--policy.pretrained_backbone_weights=null"]
    # (policy type, options, data, bf16 autocast). The demo trains in float32 on a CPU and under bf16
    # autocast on a GPU (examples/demo.sh, DEMO_AMP=auto); autocast rows are measured against the bf16
    # matmul rate, and added on a CPU that multiplies bf16 natively.
    configs = {
        "icrt_histat, state": ("icrt_histat", policy_args, state, False),
        "icrt_histat, 64x64 camera": ("icrt_histat", policy_args, camera, False),
        "LeRobot ACT, state": ("act", act_args, state, False),
        "LeRobot ACT, 64x64 camera": ("act", act_args, camera, False),
    }
    if args.device != "cpu" or native_bf16():
        configs["icrt_histat, state, bf16 autocast"] = ("icrt_histat", policy_args, state, True)
        configs["LeRobot ACT, state, bf16 autocast"] = ("act", act_args, state, True)
    info = {"cpu": cpu_model(platform.processor() or "unknown"), "cores": os.cpu_count(), "threads": args.threads,
            "cpu_features": cpu_features(), "torch": torch.__version__, "device": args.device,
            "load_average_start": list(os.getloadavg())}
    print(f"machine: {info['cpu']}, {info['cores']} cores, {args.threads} torch threads, load {info['load_average_start']}")
    d_model = next((int(a.split("=")[1]) for a in policy_args if a.startswith("--policy.d_model=")), 256)
    rates = matmul_rates(args.device, d_model, tokens=bs * 32)
    fp32 = rates["float32"]["best"]
    bf16 = (f"bf16 best {rates['bfloat16']['best']:.0f} GFLOP/s" if "bfloat16" in rates
            else "bf16 not timed (emulated on this CPU)")
    print(f"matmul rate fp32: {fp32:.0f} GFLOP/s (4096^2 {rates['float32']['square_4096']:.0f}); {bf16}; "
          f"CPU features {' '.join(info['cpu_features']) or 'unknown'}")

    rows = {}
    for name, (ptype, pargs, (root, repo_id), amp) in configs.items():
        torch.manual_seed(0)
        cfg, policy, pre, ds = build(ptype, root, repo_id, pargs, args.device)
        bare = bare_step(cfg, policy, pre, ds, bs, steps, args.device, amp=amp)
        dtype = "bfloat16" if amp else "float32"
        bare["matmul_dtype"] = dtype
        bare["fraction_of_matmul_rate"] = bare["achieved_gflops"] / rates[dtype]["best"]
        row = {"bare_step": bare}
        print(f"{name:40s} bare step: {bare['samples_per_s']:7.1f} samples/s, {bare['flops_per_sample'] / 1e9:.2f} "
              f"GFLOP/sample, {bare['achieved_gflops']:.0f} GFLOP/s = {100 * bare['fraction_of_matmul_rate']:.0f}% "
              f"of the {dtype} matmul rate", flush=True)
        if not args.skip_lerobot_train:
            out = REPO / "outputs" / "bench_train" / re.sub(r"\W+", "_", name)
            loop = lerobot_train([f"--policy.type={ptype}", *[a for a in pargs if "type=" not in a[:16]],
                                  f"--policy.use_amp={str(amp).lower()}"], root,
                                 repo_id, bs, train_steps, args.workers, args.device, out, args.threads)
            loop["speedup_vs_baseline"] = loop["samples_per_s"] / args.baseline_samples_per_s
            row["lerobot_train"] = loop
            print(f"{'':40s} lerobot-train: {loop['samples_per_s']:7.1f} samples/s (updt_s {loop['updt_s']:.3f}, "
                  f"data_s {loop['data_s']:.3f}) = {loop['speedup_vs_baseline']:.1f}x the baseline", flush=True)
        rows[name] = row
        del policy

    info["load_average_end"] = list(os.getloadavg())
    demo_row = rows["icrt_histat, state"] if args.device == "cpu" else rows["icrt_histat, state, bf16 autocast"]
    result = {"machine": info, "command": " ".join(["benchmarks/train_throughput.py", *(argv or sys.argv[1:])]),
              "batch_size": bs, "demo_policy_args": policy_args, "matmul_rate_gflops": rates,
              "baseline_samples_per_s": args.baseline_samples_per_s, "runs": rows,
              "targets": {"lerobot_train_5x_baseline_at_demo_settings": demo_row.get("lerobot_train", {}).get(
                              "speedup_vs_baseline", float("nan")) >= 5,
                          "bare_step_50pct_matmul_fp32": rows["icrt_histat, state"]["bare_step"][
                              "fraction_of_matmul_rate"] >= 0.5,
                          "bare_step_50pct_matmul_at_demo_settings": demo_row["bare_step"][
                              "fraction_of_matmul_rate"] >= 0.5}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    lines = ["| configuration | bare step samples/s | GFLOP/sample | GFLOP/s | % of matmul rate (dtype) | "
             "lerobot-train samples/s | data_s / updt_s | vs baseline |", "|---|---|---|---|---|---|---|---|"]
    for name, row in rows.items():
        b, lt = row["bare_step"], row.get("lerobot_train")
        lines.append(f"| {name} | {b['samples_per_s']:.1f} | {b['flops_per_sample'] / 1e9:.2f} | {b['achieved_gflops']:.0f} | "
                     f"{100 * b['fraction_of_matmul_rate']:.0f}% ({b['matmul_dtype']}) | "
                     + (f"{lt['samples_per_s']:.1f} | {lt['data_s']:.3f} / {lt['updt_s']:.3f} | "
                        f"{lt['speedup_vs_baseline']:.1f}x |" if lt else "- | - | - |"))
    md = (f"Machine: {info['cpu']}, {info['cores']} cores, {args.threads} torch threads, {args.device}; "
          f"CPU features {' '.join(info['cpu_features']) or 'unknown'}; fp32 matmul rate {fp32:.0f} GFLOP/s, {bf16}; "
          f"batch {bs}; "
          f"load average {info['load_average_start']} -> {info['load_average_end']}.\n"
          f"Command: `{result['command']}`. Baseline: {args.baseline_samples_per_s:.0f} samples/s.\n\n" + "\n".join(lines) + "\n")
    args.out.with_suffix(".md").write_text(md)
    print("\n" + md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
