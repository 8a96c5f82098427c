"""Speed of the seven action tokenizers against the machine's own matrix-multiply rate.

For every tokenizer, on a batch of 256 x S=16 seven-dimensional actions (float32, CPU):

- training step: forward + backward of the tokenizer's own loss + one AdamW step;
- encode: ``tokenizer.encode`` without autograd, in actions per second;
- the floor: ``flops_per_action`` (encode and training step) divided by the float32 GEMM rate measured
  in the same run, both for a large 2048 x 2048 GEMM (peak) and for a GEMM at the tokenizers' own
  layer shape (B*S x 208) @ (208 x 208) (what small layers can reach); the table shows the fraction of
  each rate a tokenizer reaches.

Targets (reported met / not met with the numbers): HiST-AT encode >= 60% of the measured matmul rate;
HiST-AT training-step time ratio vs LipVQ-VAE divided by their FLOP ratio <= 1.1. When HiST-AT misses
a target, the script profiles it (``torch.profiler``) and stores the top operators in the JSON.

Run: ``.venv/bin/python benchmarks/tokenizer_speed.py`` (``--quick`` for a smoke run). Writes
``results/tokenizer_speed.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

from lerobot_histat.bench.machine import cpu_model

import torch

from lerobot_histat.datasets.synthetic import smooth_trajectories

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from lerobot_histat.tokenizers import REGISTRY, TokenizerConfig, make_tokenizer  # noqa: E402

logger = logging.getLogger("tokenizer_speed")
ORDER = ["histat", "lipvq", "vq", "lfq", "fast", "bin", "mlp"]
ENCODE_TARGET = 0.60  # HiST-AT encode must reach this fraction of the matmul rate
TRAIN_TARGET = 1.10  # (time ratio HiST-AT / LipVQ) / (FLOP ratio) must stay at or below this


# -- measurement helpers ----------------------------------------------------------------------------
def median_time(fn: Callable[[], object], warmup: int, repeats: int) -> dict[str, float]:
    """Median (and quartiles) of ``repeats`` wall-clock timings after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    q = statistics.quantiles(times, n=4) if len(times) >= 2 else [times[0]] * 3
    return {"median_s": statistics.median(times), "q1_s": q[0], "q3_s": q[2], "repeats": repeats}


def paired(fn_a: Callable[[], object], fn_b: Callable[[], object], warmup: int, repeats: int) -> dict[str, float]:
    """Time ``fn_a`` and ``fn_b`` alternately (a, b, a, b, ...) and return the median of the per-pair
    time ratios a/b. On a shared machine the load changes from second to second; a pair measured back
    to back sees (nearly) the same load, so the ratio is far steadier than a ratio of two medians
    taken minutes apart."""
    for _ in range(warmup):
        fn_a()
        fn_b()
    ta, tb = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn_a()
        t1 = time.perf_counter()
        fn_b()
        t2 = time.perf_counter()
        ta.append(t1 - t0)
        tb.append(t2 - t1)
    ratios = [a / b for a, b in zip(ta, tb)]
    q = statistics.quantiles(ratios, n=4) if len(ratios) >= 2 else [ratios[0]] * 3
    return {"ratio_median": statistics.median(ratios), "ratio_q1": q[0], "ratio_q3": q[2],
            "a_median_s": statistics.median(ta), "b_median_s": statistics.median(tb),
            # Best-of timings: the least-disturbed run of each side (timeit's advice for shared machines).
            "a_min_s": min(ta), "b_min_s": min(tb), "ratio_of_mins": min(ta) / min(tb), "repeats": repeats}


def gemm_fn(m: int, k: int, n: int, inner: int = 1) -> tuple[Callable[[], None], int]:
    """A float32 ``(m x k) @ (k x n)`` product run ``inner`` times, and its FLOPs (2 m k n each)."""
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(m, k, generator=g), torch.randn(k, n, generator=g)
    out = torch.empty(m, n)

    def run():
        for _ in range(inner):
            torch.mm(a, b, out=out)

    return run, 2 * m * k * n * inner


def gemm_chain_fn(rows: int, shapes: list[tuple[int, int]]) -> tuple[Callable[[], None], int]:
    """The bare matrix products of a layer stack, ``(rows x k) @ (k x n)`` for each ``(k, n)``, and their
    FLOPs: what a tokenizer's encode would cost if it were nothing but its GEMMs at its own shapes."""
    g = torch.Generator().manual_seed(0)
    ops = [(torch.randn(rows, k, generator=g), torch.randn(k, n, generator=g), torch.empty(rows, n))
           for k, n in shapes]

    def run():
        for a, b, out in ops:
            torch.mm(a, b, out=out)

    return run, sum(2 * rows * k * n for k, n in shapes)


def gemm_rate(m: int, k: int, n: int, warmup: int, repeats: int) -> dict[str, float]:
    """float32 ``(m x k) @ (k x n)`` GFLOP/s, median over repeats."""
    run, flops = gemm_fn(m, k, n)
    t = median_time(run, warmup, repeats)
    return {"shape": f"({m}x{k})@({k}x{n})", "gflops": flops / t["median_s"] / 1e9, **t}


def machine_info() -> dict[str, object]:
    cpu = cpu_model("unknown")
    return {
        "cpu_model": cpu,
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch_version": torch.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "mkldnn": torch.backends.mkldnn.is_available(),
        # Other work on the machine slows every timing; the load average says how busy it was.
        "load_average_1_5_15min": list(os.getloadavg()),
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


# -- per-tokenizer benchmark ------------------------------------------------------------------------
def build(name: str, action_dim: int, seq_len: int, fit_data: tuple[torch.Tensor, torch.Tensor]):
    torch.manual_seed(0)
    cls = TokenizerConfig.get_choice_class(name)
    # Only chunk tokenizers (FAST) have a chunk length; the others encode each action on its own.
    kw = {"seq_len": seq_len} if "seq_len" in {f.name for f in dataclasses.fields(cls)} else {}
    tok = make_tokenizer(cls(action_dim=action_dim, **kw))
    if tok.requires_fit:
        tok.fit(*fit_data)
    return tok


def bench_tokenizer(name: str, acts: torch.Tensor, ts: torch.Tensor, fit_data, warmup: int,
                    repeats: int) -> dict[str, object]:
    b, s, d = acts.shape
    tok = build(name, d, s, fit_data)
    params = [p for p in tok.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-3, weight_decay=1e-4)

    def train_step():
        opt.zero_grad(set_to_none=True)
        out = tok(acts, ts)
        out.loss.backward()
        opt.step()

    tok.train()
    train = median_time(train_step, warmup, repeats)
    tok.eval()

    def encode():
        with torch.no_grad():
            tok.encode(acts, ts)

    enc = median_time(encode, warmup, repeats)
    row: dict[str, object] = {
        "name": name,
        "class": type(tok).__name__,
        "n_params": sum(p.numel() for p in tok.parameters()),
        "train_step": train,
        "encode": enc,
        "encode_actions_per_s": b * s / enc["median_s"],
        "train_actions_per_s": b * s / train["median_s"],
        "flops_per_action_encode": tok.flops_per_action(False),
        "flops_per_action_train": tok.flops_per_action(True),
    }
    if name == "fast":
        # BPE is string work, not FLOPs: time it on its own (same coefficients as encode uses).
        with torch.no_grad():
            q = tok.coefficients(acts)
        row["fast_bpe"] = median_time(lambda: tok._tokenize(q), warmup, repeats)
        row["fast_tokens_per_chunk"] = float((tok._tokenize(q) >= 0).sum(-1).float().mean())
    return row, tok


def profile(tok, acts: torch.Tensor, ts: torch.Tensor, training: bool, top: int = 12) -> list[dict]:
    """Top operators by self CPU time for a few encode calls or training steps."""
    from torch.profiler import ProfilerActivity, profile as tprofile

    opt = torch.optim.AdamW([p for p in tok.parameters() if p.requires_grad], lr=1e-3)
    tok.train(training)

    def once():
        if training:
            opt.zero_grad(set_to_none=True)
            tok(acts, ts).loss.backward()
            opt.step()
        else:
            with torch.no_grad():
                tok.encode(acts, ts)

    once()
    with tprofile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(5):
            once()
    events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in events) or 1.0
    return [{"op": e.key, "self_cpu_ms_per_call": e.self_cpu_time_total / 5 / 1e3,
             "share": e.self_cpu_time_total / total, "calls_per_iter": e.count / 5} for e in events[:top]]


# -- report ---------------------------------------------------------------------------------------
def print_table(rows: list[dict], peak: float, small: float) -> None:
    head = (f"{'tokenizer':<8} {'train ms':>9} {'encode ms':>9} {'enc act/s':>11} {'FLOP/act enc':>12} "
            f"{'FLOP/act trn':>12} {'enc GF/s':>9} {'enc %peak':>9} {'enc %small':>10} {'trn GF/s':>9} "
            f"{'trn %small':>10}")
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['name']:<8} {r['train_step']['median_s'] * 1e3:>9.2f} {r['encode']['median_s'] * 1e3:>9.2f} "
              f"{r['encode_actions_per_s']:>11.3g} {r['flops_per_action_encode']:>12,d} "
              f"{r['flops_per_action_train']:>12,d} {r['encode_gflops']:>9.2f} "
              f"{100 * r['encode_frac_peak']:>8.1f}% {100 * r['encode_frac_small']:>9.1f}% "
              f"{r['train_gflops']:>9.2f} {100 * r['train_frac_small']:>9.1f}%")
    print(f"matmul rate: 2048^3 GEMM {peak:.1f} GFLOP/s, small-layer GEMM {small:.1f} GFLOP/s (float32)")


def run_once(args: argparse.Namespace, threads: int, warmup: int, repeats: int) -> dict[str, object]:
    """All measurements with ``threads`` torch threads: GEMM rates, every tokenizer, both targets."""
    pair_repeats = args.pair_repeats if args.pair_repeats is not None else 3 * repeats
    b, s, d = args.batch, args.seq_len, args.action_dim
    acts = smooth_trajectories(b, s, d, seed=0)
    ts = torch.linspace(0, 1, s).expand(b, s).contiguous()
    n_ep, ep_len = (40, 100) if args.quick else (200, 200)
    fit_acts = smooth_trajectories(n_ep, ep_len, d, seed=1).reshape(-1, d)
    fit_data = (fit_acts, torch.arange(n_ep).repeat_interleave(ep_len))

    torch.set_num_threads(threads)
    load_before = list(os.getloadavg())
    logger.info("run with %d torch threads: matmul rates (float32)", torch.get_num_threads())
    gemm_peak = gemm_rate(2048, 2048, 2048, warmup=2 if args.quick else 3, repeats=3 if args.quick else 10)
    gemm_small = gemm_rate(b * s, 208, 208, warmup=warmup, repeats=repeats)

    rows, toks = [], {}
    for name in args.tokenizers:
        logger.info("benchmarking %s", name)
        row, toks[name] = bench_tokenizer(name, acts, ts, fit_data, warmup, repeats)
        rows.append(row)
    # Re-measure the small GEMM after the tokenizers (thermal / frequency drift shows up as a change).
    gemm_small_after = gemm_rate(b * s, 208, 208, warmup=warmup, repeats=repeats)
    load_after = list(os.getloadavg())

    peak, small = gemm_peak["gflops"], gemm_small["gflops"]
    for r in rows:
        r["encode_gflops"] = r["flops_per_action_encode"] * r["encode_actions_per_s"] / 1e9
        r["train_gflops"] = r["flops_per_action_train"] * r["train_actions_per_s"] / 1e9
        r["encode_frac_peak"] = r["encode_gflops"] / peak
        r["encode_frac_small"] = r["encode_gflops"] / small
        r["train_frac_peak"] = r["train_gflops"] / peak
        r["train_frac_small"] = r["train_gflops"] / small
    print(f"\n== {threads} torch thread(s); load average before {load_before[0]:.1f}, after {load_after[0]:.1f} ==")
    print_table(rows, peak, small)

    by = {r["name"]: r for r in rows}
    targets: dict[str, object] = {}
    if "histat" in by:
        h = by["histat"]
        targets["histat_encode_vs_matmul"] = {
            "target": f">= {ENCODE_TARGET:.0%} of the measured matmul rate",
            "fraction_of_small_gemm": h["encode_frac_small"],
            "fraction_of_2048_gemm": h["encode_frac_peak"],
            "met_vs_small_gemm": h["encode_frac_small"] >= ENCODE_TARGET,
            "met_vs_2048_gemm": h["encode_frac_peak"] >= ENCODE_TARGET,
        }
    if "histat" in by and "lipvq" in by:
        h, lv = by["histat"], by["lipvq"]
        time_ratio = h["train_step"]["median_s"] / lv["train_step"]["median_s"]
        flop_ratio = h["flops_per_action_train"] / lv["flops_per_action_train"]
        targets["histat_train_vs_lipvq"] = {
            "target": f"(time ratio / FLOP ratio) <= {TRAIN_TARGET}",
            "time_ratio": time_ratio,
            "flop_ratio": flop_ratio,
            "normalised_ratio": time_ratio / flop_ratio,
            "met": time_ratio / flop_ratio <= TRAIN_TARGET,
        }
    # The two targets again, each measured as back-to-back pairs (robust to a changing machine load).
    if "histat" in toks:
        h = toks["histat"]
        gemm, gemm_flops = gemm_fn(b * s, 208, 208)

        def h_encode():
            with torch.no_grad():
                h.encode(acts, ts)

        pr = paired(h_encode, gemm, warmup, pair_repeats)
        # rate(encode) / rate(gemm) = (F_enc / t_enc) / (F_gemm / t_gemm) = (F_enc / F_gemm) / (t_enc / t_gemm)
        frac = by["histat"]["flops_per_action_encode"] * b * s / gemm_flops / pr["ratio_median"]
        scale = by["histat"]["flops_per_action_encode"] * b * s / gemm_flops
        targets["histat_encode_vs_matmul"].update(
            paired_fraction_of_small_gemm=frac, paired=pr, met_paired=frac >= ENCODE_TARGET,
            paired_fraction_iqr=[scale / pr["ratio_q3"], scale / pr["ratio_q1"]],
            best_of_fraction_of_small_gemm=scale / pr["ratio_of_mins"],
            met_best_of=scale / pr["ratio_of_mins"] >= ENCODE_TARGET)
        # The same encode against the bare GEMMs at HiST-AT's own encode shapes (encoder, f_psi, level-1
        # search): the rate its layer shapes allow, with all non-GEMM work removed.
        hc = h.config
        dims = [d, *getattr(hc, "encoder_dims", [64, 128]), getattr(hc, "latent_dim", 208)]
        shapes = [*zip(dims[:-1], dims[1:]), (dims[-1], getattr(hc, "n_sub_codes", 64))]
        chain, chain_flops = gemm_chain_fn(b * s, shapes)
        pr_own = paired(h_encode, chain, warmup, pair_repeats)
        own_scale = by["histat"]["flops_per_action_encode"] * b * s / chain_flops
        targets["histat_encode_vs_matmul"].update(
            own_shapes=[f"({b * s}x{k})@({k}x{n})" for k, n in shapes],
            own_shapes_gflops_best=chain_flops / pr_own["b_min_s"] / 1e9,
            small_gemm_gflops_best=gemm_flops / pr["b_min_s"] / 1e9,
            histat_encode_gflops_best=by["histat"]["flops_per_action_encode"] * b * s / pr["a_min_s"] / 1e9,
            best_of_fraction_of_own_shapes=own_scale / pr_own["ratio_of_mins"],
            paired_fraction_of_own_shapes=own_scale / pr_own["ratio_median"], paired_own=pr_own)
    if "histat" in toks and "lipvq" in toks:
        steps = {}
        for name in ("histat", "lipvq"):
            tok = toks[name].train()
            opt = torch.optim.AdamW([p for p in tok.parameters() if p.requires_grad], lr=1e-3, weight_decay=1e-4)

            def step(tok=tok, opt=opt):
                opt.zero_grad(set_to_none=True)
                tok(acts, ts).loss.backward()
                opt.step()

            steps[name] = step
        pr = paired(steps["histat"], steps["lipvq"], warmup, pair_repeats)
        t = targets["histat_train_vs_lipvq"]
        norm = pr["ratio_median"] / t["flop_ratio"]
        t.update(paired_time_ratio=pr["ratio_median"], paired_normalised_ratio=norm, paired=pr,
                 met_paired=norm <= TRAIN_TARGET,
                 paired_normalised_iqr=[pr["ratio_q1"] / t["flop_ratio"], pr["ratio_q3"] / t["flop_ratio"]],
                 best_of_normalised_ratio=pr["ratio_of_mins"] / t["flop_ratio"],
                 met_best_of=pr["ratio_of_mins"] / t["flop_ratio"] <= TRAIN_TARGET)

    print()
    for key, t in targets.items():
        if key == "histat_encode_vs_matmul":
            print(f"HiST-AT encode: {t['fraction_of_small_gemm']:.1%} of the small-layer GEMM rate "
                  f"({'met' if t['met_vs_small_gemm'] else 'NOT met'}), {t['fraction_of_2048_gemm']:.1%} of the "
                  f"2048^3 GEMM rate ({'met' if t['met_vs_2048_gemm'] else 'NOT met'}); paired with the small "
                  f"GEMM: {t['paired_fraction_of_small_gemm']:.1%} (IQR {t['paired_fraction_iqr'][0]:.1%}-"
                  f"{t['paired_fraction_iqr'][1]:.1%}) ({'met' if t['met_paired'] else 'NOT met'}); best-of: "
                  f"{t['best_of_fraction_of_small_gemm']:.1%} ({'met' if t['met_best_of'] else 'NOT met'}); "
                  f"target {t['target']}")
            print(f"  best-of rates: HiST-AT encode {t['histat_encode_gflops_best']:.1f} GFLOP/s, small GEMM "
                  f"{t['small_gemm_gflops_best']:.1f}, bare GEMMs at HiST-AT's own shapes "
                  f"{t['own_shapes_gflops_best']:.1f} -> encode reaches {t['best_of_fraction_of_own_shapes']:.1%} "
                  f"of its own shapes' GEMM rate (paired median {t['paired_fraction_of_own_shapes']:.1%})")
        else:
            print(f"HiST-AT / LipVQ training step: time ratio {t['time_ratio']:.2f}, FLOP ratio {t['flop_ratio']:.2f}, "
                  f"normalised {t['normalised_ratio']:.2f} ({'met' if t['met'] else 'NOT met'}); paired: time "
                  f"ratio {t['paired_time_ratio']:.2f}, normalised {t['paired_normalised_ratio']:.2f} (IQR "
                  f"{t['paired_normalised_iqr'][0]:.2f}-{t['paired_normalised_iqr'][1]:.2f}) "
                  f"({'met' if t['met_paired'] else 'NOT met'}); best-of: normalised "
                  f"{t['best_of_normalised_ratio']:.2f} ({'met' if t['met_best_of'] else 'NOT met'}); "
                  f"target {t['target']}")
    if "fast" in by:
        f = by["fast"]
        print(f"FAST: BPE encode {f['fast_bpe']['median_s'] * 1e3:.1f} ms of {f['encode']['median_s'] * 1e3:.1f} ms "
              f"encode; {f['fast_tokens_per_chunk']:.1f} tokens per chunk of {s * d} coefficients")

    profiles = {}
    missed = any(not v for t in targets.values() for k, v in t.items() if k.startswith("met"))
    if "histat" in toks and (missed or args.profile):
        profiles["histat_encode"] = profile(toks["histat"], acts, ts, training=False)
        profiles["histat_train_step"] = profile(toks["histat"], acts, ts, training=True)
        if "lipvq" in toks:
            profiles["lipvq_train_step"] = profile(toks["lipvq"], acts, ts, training=True)
        for key, ops in profiles.items():
            print(f"\nprofile {key} (top ops by self CPU time, per iteration):")
            for o in ops[:8]:
                print(f"  {o['op']:<40} {o['self_cpu_ms_per_call']:8.3f} ms  {o['share']:6.1%}  "
                      f"x{o['calls_per_iter']:.0f}")

    return {
        "threads": threads,
        "load_average_before": load_before,
        "load_average_after_timings": load_after,
        "matmul": {"gemm_2048": gemm_peak, "gemm_small": gemm_small, "gemm_small_after": gemm_small_after},
        "tokenizers": rows,
        "targets": targets,
        "profiles": profiles,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="few repeats, for a smoke run")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--seq-len", type=int, default=16)
    ap.add_argument("--action-dim", type=int, default=7)
    ap.add_argument("--warmup", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--pair-repeats", type=int, default=None,
                    help="pairs for the two paired target measurements (default 3 x repeats)")
    ap.add_argument("--tokenizers", nargs="*", default=ORDER, help=f"subset of {ORDER}")
    ap.add_argument("--threads", type=int, nargs="+", default=[os.cpu_count() or 1],
                    help="torch thread counts, one full run each (default: all cores, os.cpu_count()); "
                    "the first is the headline run")
    ap.add_argument("--profile", action="store_true", help="profile HiST-AT even if it meets its targets")
    ap.add_argument("--out", type=Path, default=Path("results/tokenizer_speed.json"))
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("lerobot_histat").setLevel(logging.WARNING)

    if min(args.threads) < 1:
        ap.error(f"--threads must be >= 1, got {args.threads}")
    warmup = args.warmup if args.warmup is not None else (1 if args.quick else 3)
    repeats = args.repeats if args.repeats is not None else (3 if args.quick else 15)
    unknown = [n for n in args.tokenizers if n not in REGISTRY]
    if unknown:
        ap.error(f"unknown tokenizers {unknown}; registered: {sorted(REGISTRY)}")
    if args.out.exists() and args.out.is_dir():
        ap.error(f"--out {args.out} is a directory; give a file path")

    machine = machine_info()
    runs = [run_once(args, t, warmup, repeats) for t in args.threads]
    b, s, d = args.batch, args.seq_len, args.action_dim
    result = {
        "benchmark": "tokenizer_speed",
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "machine": machine,
        "settings": {"batch": b, "seq_len": s, "action_dim": d, "warmup": warmup, "repeats": repeats,
                     "pair_repeats": args.pair_repeats if args.pair_repeats is not None else 3 * repeats,
                     "quick": args.quick, "dtype": "float32", "device": "cpu",
                     "optimizer": "AdamW(lr=1e-3, weight_decay=1e-4)"},
        # The first thread count (default: all cores) is the headline run; all runs are in "runs".
        **{k: runs[0][k] for k in ("threads", "matmul", "tokenizers", "targets", "profiles")},
        "runs": runs,
        "notes": [
            "FLOPs per action come from each tokenizer's flops_per_action (2 x multiply-adds; see their "
            "docstrings for what each counts). FAST's BPE is string work and is not counted in FLOPs; "
            "its time is reported separately as fast_bpe.",
            "bin and FAST have no self-supervised loss (0-tensor with a graph path), so their training "
            "step is forward + a zero backward + AdamW over their embedding tables.",
            "fractions: achieved GFLOP/s = flops_per_action x actions/s, divided by the GEMM rate "
            "measured in this run (gemm_2048 = peak, gemm_small = (B*S x 208) @ (208 x 208)).",
            "paired_* values time the two sides back to back, alternating, and take the median of the "
            "per-pair ratios: on a shared machine they are steadier than ratios of separately taken medians. "
            "best_of_* use the fastest timing of each side in those pairs (the least-disturbed run).",
        ],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2))
    tmp.replace(args.out)  # atomic: an interrupted run never leaves a half-written result
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
