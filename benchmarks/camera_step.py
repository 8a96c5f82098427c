"""Where a camera training step of icrt_histat spends its time, and what each speed-up buys.

On batches the real pre-processor makes from a recorded ManiSkill PickCube dataset (one 64x64 RGB camera,
``benchmarks/train_throughput.py``'s recording), with the demo's policy options
(``configs/icrt_histat_cpu.args``), measured in one run so that every figure is a ratio to a baseline timed
beside it (the machines are shared and noisy):

1. **Frames per batch**: the camera frames a step encodes (query windows + prompts) and how many of them are
   distinct (a query window padded at an episode's start repeats its first frame).
2. **Where the time goes**: the camera trunk's forward + backward over the batch's frames, timed alone,
   against the whole step (forward + backward + AdamW).
3. **The ceiling**: the FLOP rate the trunk's convolutions reach alone on a large batch of frames, and the
   samples/s a step would reach if it cost only its trunk FLOPs at that rate.
4. **Variants**, bare step samples/s (median over rounds that alternate the variants):
   ``naive`` (every frame encoded, the previous behaviour), ``dedup`` (each distinct frame once: exact),
   ``dedup + channels_last``, and the lighter trunk ``plain_conv`` (ManiSkill's RGB-baseline CNN, with dedup;
   not the same model, so not the same loss).
   The exact variants' loss on the same batch and weights is compared with the naive one.
5. **The lerobot-train loop** (subprocess, LeRobot's DataLoader): samples/s from LeRobot's log, naive against
   the best exact variant and ``plain_conv``.

    python benchmarks/camera_step.py            # ~25 min on 2 cores
    python benchmarks/camera_step.py --quick    # fewer rounds, shorter lerobot-train runs

Writes ``results/camera_step.json`` and ``results/camera_step.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from benchmarks.train_throughput import batch_size_of_demo, batches, build, demo_policy_args, lerobot_train, record  # noqa: E402
from lerobot_histat.bench.machine import cpu_features, machine_info  # noqa: E402
from lerobot_histat.policies.vision_trunks import distinct_frames  # noqa: E402

CAMERA = "observation.images.base_camera"
VARIANTS = {
    "naive": ["--policy.dedup_frames=false", "--policy.channels_last=false"],
    "dedup": ["--policy.dedup_frames=true", "--policy.channels_last=false"],
    "dedup + channels_last": ["--policy.dedup_frames=true", "--policy.channels_last=true"],
    "plain_conv (dedup)": ["--policy.vision_backbone=plain_conv", "--policy.dedup_frames=true",
                           "--policy.channels_last=false"],
}
EXACT = ("dedup", "dedup + channels_last")


def frames_of(batch: dict) -> dict:
    """The camera frames one step encodes, and how many are distinct."""
    q = batch[CAMERA].flatten(0, 1)
    p = batch[f"prompt.{CAMERA}"].flatten(0, 1) if f"prompt.{CAMERA}" in batch else q[:0]
    return {"query": int(q.shape[0]), "query_distinct": int(distinct_frames(q)[0].numel()),
            "prompt": int(p.shape[0]), "prompt_distinct": int(distinct_frames(p)[0].numel()) if len(p) else 0}


def step_fn(cfg, policy):
    optimizer = cfg.get_optimizer_preset().build(policy.get_optim_params())
    clip = cfg.get_optimizer_preset().grad_clip_norm

    def step(b):
        loss, _ = policy.forward(b)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), clip)
        optimizer.step()
        optimizer.zero_grad()
    return step


def trunk_alone(policy, frames: torch.Tensor, reps: int) -> float:
    """Seconds of the camera trunk's forward + backward over ``frames``, nothing else."""
    net = policy.model.obs_encoder.backbones[0]
    times = []
    for i in range(reps + 1):
        t0 = time.perf_counter()
        net(frames).sum().backward()
        times.append(time.perf_counter() - t0)
    net.zero_grad()
    return float(np.median(times[1:]))


def trunk_rate(policy, n_frames: int, shape) -> tuple[float, float]:
    """(GFLOP per frame for forward + backward, GFLOP/s) of the trunk alone on ``n_frames`` random frames."""
    from torch.utils.flop_counter import FlopCounterMode

    net = policy.model.obs_encoder.backbones[0]
    x = torch.rand(n_frames, *shape)
    with FlopCounterMode(display=False) as fc:
        net(x).sum().backward()
    flops = fc.get_total_flops()
    sec = trunk_alone(policy, x, 3)
    return flops / n_frames / 1e9, flops / sec / 1e9


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--workers", type=int, default=2, help="lerobot-train --num_workers")
    ap.add_argument("--rounds", type=int, default=None, help="timed steps per variant (alternating)")
    ap.add_argument("--train_steps", type=int, default=None, help="steps of each lerobot-train run")
    ap.add_argument("--skip-lerobot-train", action="store_true")
    ap.add_argument("--out", type=Path, default=REPO / "results" / "camera_step.json")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    rounds = args.rounds or (4 if args.quick else 10)
    train_steps = args.train_steps or (30 if args.quick else 80)
    root, repo_id = record("pickcube_cam30", camera=True, episodes=30)
    base_args = demo_policy_args()
    bs = batch_size_of_demo()
    info = {**machine_info(), "cpu_features": cpu_features(), "threads": args.threads}
    print(f"machine: {info['cpu']}, {info['cores']} cores, {args.threads} threads, load {info['load_average_1_5_15min']}")

    built = {}
    for name, extra in VARIANTS.items():
        torch.manual_seed(0)
        cfg, policy, pre, ds = build("icrt_histat", root, repo_id, base_args + extra, "cpu")
        policy.train()
        built[name] = (cfg, policy, step_fn(cfg, policy))
        if name == "naive":
            pre0, ds0 = pre, ds
    # The same batches for every variant (the variants differ only in the model, not the data path).
    cfg0, policy0, _ = built["naive"]
    bs_list = batches(ds0, pre0, bs, 4)
    frames = [frames_of(b) for b in bs_list]
    mean = {k: float(np.mean([f[k] for f in frames])) for k in frames[0]}
    total, distinct = mean["query"] + mean["prompt"], mean["query_distinct"] + mean["prompt_distinct"]
    print(f"frames per batch of {bs}: {total:.0f} ({mean['query']:.0f} query + {mean['prompt']:.0f} prompt), "
          f"{distinct:.0f} distinct ({100 * distinct / total:.0f}%)", flush=True)

    # Loss of the exact variants on the same batch with the naive variant's weights.
    loss_check = {}
    ref_state = policy0.state_dict()
    with torch.no_grad():
        ref = float(policy0.forward(bs_list[0])[0])
        for name in EXACT:
            p = built[name][1]
            p.load_state_dict(ref_state)
            loss_check[name] = {"loss": float(p.forward(bs_list[0])[0]), "naive_loss": ref}
            loss_check[name]["abs_diff"] = abs(loss_check[name]["loss"] - ref)
    print("loss, same batch and weights:", {k: f"{v['loss']:.6f} vs {v['naive_loss']:.6f}" for k, v in loss_check.items()})

    # Where the time goes: the trunk alone over the naive batch's frames vs the whole naive step.
    b0 = bs_list[0]
    all_frames = torch.cat([b0[CAMERA].flatten(0, 1), b0[f"prompt.{CAMERA}"].flatten(0, 1)]).float()
    for _, _, step in built.values():  # warm-up
        step(bs_list[1])
    times = {name: [] for name in built}
    for r in range(rounds):
        for name, (_, _, step) in built.items():
            t0 = time.perf_counter()
            step(bs_list[r % len(bs_list)])
            times[name].append(time.perf_counter() - t0)
        print(f"round {r + 1}/{rounds}: " + ", ".join(f"{n} {t[-1]:.2f}s" for n, t in times.items()), flush=True)
    trunk_s = trunk_alone(policy0, all_frames, 3)
    shape = tuple(cfg0.input_features[CAMERA].shape)
    gflop_frame, rate = trunk_rate(policy0, 128, shape)
    med = {n: float(np.median(t)) for n, t in times.items()}
    rows = {n: {"step_s_median": med[n], "step_s_all": times[n], "samples_per_s": bs / med[n],
                "vs_naive": med["naive"] / med[n]} for n in built}
    ceiling = rate / (gflop_frame * total / bs)
    ceiling_distinct = rate / (gflop_frame * distinct / bs)
    breakdown = {"naive_step_s": med["naive"], "trunk_alone_s": trunk_s, "trunk_share": trunk_s / med["naive"],
                 "trunk_gflop_per_frame_fwd_bwd": gflop_frame, "trunk_conv_rate_gflops": rate,
                 "ceiling_samples_per_s_all_frames": ceiling, "ceiling_samples_per_s_distinct_frames": ceiling_distinct}
    print(f"trunk alone {trunk_s:.2f}s of a {med['naive']:.2f}s step ({100 * trunk_s / med['naive']:.0f}%); "
          f"trunk {gflop_frame:.3f} GFLOP/frame at {rate:.0f} GFLOP/s -> ceiling {ceiling:.1f} samples/s "
          f"({ceiling_distinct:.1f} on distinct frames)", flush=True)

    loop = {}
    if not args.skip_lerobot_train:
        best_exact = max(EXACT, key=lambda n: rows[n]["samples_per_s"])
        for name in ("naive", best_exact, "plain_conv (dedup)"):
            out = REPO / "outputs" / "bench_camera" / name.replace(" ", "_").replace("(", "").replace(")", "")
            loop[name] = lerobot_train([*base_args, *VARIANTS[name]], root, repo_id, bs, train_steps,
                                       args.workers, "cpu", out, args.threads)
            print(f"lerobot-train {name}: {loop[name]['samples_per_s']:.1f} samples/s", flush=True)
        for name in loop:
            loop[name]["vs_naive"] = loop[name]["samples_per_s"] / loop["naive"]["samples_per_s"]
            loop[name]["command"] = loop[name]["command"].replace(str(REPO) + "/", "")

    info["load_average_end"] = list(os.getloadavg())
    result = {"machine": info, "command": " ".join(["python benchmarks/camera_step.py", *(argv or sys.argv[1:])]),
              "dataset": str(root.relative_to(REPO)), "batch_size": bs, "policy_args": base_args,
              "variants": {n: VARIANTS[n] for n in VARIANTS}, "frames_per_batch": mean, "loss_check": loss_check,
              "breakdown": breakdown, "bare_step": rows, "lerobot_train": loop}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    lines = [f"Machine: {info['cpu']}, {info['cores']} cores, {args.threads} torch threads, CPU features "
             f"{' '.join(info['cpu_features'])}; load average {info['load_average_1_5_15min']} -> "
             f"{info['load_average_end']}; git {info['git'][:7]}.",
             f"Command: `{result['command']}`. Data: {result['dataset']} (30 PickCube demos, one 64x64 RGB camera); "
             f"batch {bs}; the demo's policy options.", "",
             f"Frames a step encodes: {total:.0f} ({mean['query']:.0f} query + {mean['prompt']:.0f} prompt), "
             f"{distinct:.0f} distinct ({100 * distinct / total:.0f}%).",
             f"The trunk alone (forward + backward over those frames): {trunk_s:.2f} s of a {med['naive']:.2f} s naive "
             f"step ({100 * trunk_s / med['naive']:.0f}%). Trunk: {gflop_frame:.3f} GFLOP per frame (forward + "
             f"backward) at {rate:.0f} GFLOP/s on 128 frames alone; a step that cost only its trunk FLOPs would "
             f"run at {ceiling:.1f} samples/s ({ceiling_distinct:.1f} encoding distinct frames only).", "",
             "| variant | exact | bare step s (median of %d) | samples/s | vs naive | lerobot-train samples/s | vs naive |" % rounds,
             "|---|---|---|---|---|---|---|"]
    for n, r in rows.items():
        lt = loop.get(n)
        exact = "yes (loss diff %.1e)" % loss_check[n]["abs_diff"] if n in loss_check else (
            "reference" if n == "naive" else "no (another trunk)")
        lines.append(f"| {n} | {exact} | {r['step_s_median']:.2f} | {r['samples_per_s']:.1f} | {r['vs_naive']:.2f}x | "
                     + (f"{lt['samples_per_s']:.1f} | {lt['vs_naive']:.2f}x |" if lt else "- | - |"))
    md = "\n".join(lines) + "\n"
    args.out.with_suffix(".md").write_text(md)
    print("\n" + md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
