"""Latent smoothness of the seven tokenizers (the paper's Table "Smoothness comparisons"), on a recorded
dataset, next to the paper's numbers.

Each tokenizer encodes N = 500 consecutive actions of the dataset (normalised with the dataset's
mean/std, as the policy's pre-processor does; episodes in dataset order, never bridged) and
:func:`lerobot_histat.metrics.tokenizer_smoothness` scores the trajectory of its per-action embeddings
(the least-energy score of :mod:`lerobot_histat.metrics.smoothness`; lower is smoother). The same
score of the normalised actions themselves is printed as a reference row.

Two modes:

- default: every tokenizer is built with its default config (seed ``--seed``) and trained standalone
  for ``--steps`` steps on windows of ``--seq-len`` consecutive actions of the dataset, with its own
  losses (AdamW, lr 1e-3, weight decay 1e-4: the policy's tokenizer parameter group), timestamps
  ``frame_index / (episode_length - 1)`` and padding past episode ends, as the policy hands them over.
  Tokenizers whose embeddings only a policy trains (``trained_by_policy``: mlp, bin, fast) are fitted
  where they need it (bin, fast) and scored as initialised: their own loss trains no embedding (MLP's
  trains only a probe decoder), so standalone training could not change what is scored. The table
  says so in its "scored" column.
- ``--checkpoint NAME=PATH`` (repeatable): score the tokenizer inside a trained policy checkpoint
  (``PATH`` = a ``pretrained_model`` folder, or its ``model.safetensors``): the tokenizer config is
  the ``tokenizer`` entry of the policy's ``config.json``, the weights the keys under the policy's
  ``tokenizer.`` submodule.

    .venv/bin/python benchmarks/smoothness_table.py
    .venv/bin/python benchmarks/smoothness_table.py --checkpoint histat=outputs/train/x/checkpoints/last/pretrained_model

Writes ``results/smoothness.json`` and ``results/smoothness.md`` (``--checkpoint`` runs:
``results/smoothness_checkpoints.*``).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import time
from pathlib import Path

from lerobot_histat.bench.machine import cpu_model

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from lerobot_histat.metrics import least_energy_smoothness  # noqa: E402
from lerobot_histat.metrics.smoothness import normalised_dataset_actions, score_tokenizer  # noqa: E402
from lerobot_histat.tokenizers import REGISTRY, TokenizerConfig, make_tokenizer  # noqa: E402
from lerobot_histat.tokenizers.checkpoint import load_policy_tokenizer  # noqa: E402

logger = logging.getLogger("smoothness_table")
REPO = Path(__file__).resolve().parents[1]
ORDER = ["mlp", "bin", "fast", "vq", "lfq", "lipvq", "histat"]  # the paper's column order
LABELS = {"mlp": "MLP", "bin": "Bin", "fast": "FAST", "vq": "VQ-VAE", "lfq": "LFQ-VAE", "lipvq": "LipVQ-VAE",
          "histat": "HiST-AT"}
# Table "Smoothness comparisons" of the paper (500 action latents from RoboCasa; formula not given).
PAPER = {"mlp": 5.71, "bin": 12.57, "fast": 5.67, "vq": 4.79, "lfq": 2.34, "lipvq": 0.63, "histat": 0.11}


# -- data ---------------------------------------------------------------------------------------------
def load_actions(root: Path, repo_id: str) -> dict[str, np.ndarray]:
    try:
        return normalised_dataset_actions(root, repo_id)
    except FileNotFoundError as e:
        raise SystemExit(str(e)) from None


class WindowSampler:
    """Random windows of ``seq_len`` consecutive actions, padded past their episode's end (the last
    action repeated, ``action_is_pad`` True), with normalised episode timestamps."""

    def __init__(self, data: dict[str, np.ndarray], seq_len: int, seed: int):
        a, ep = data["actions"], data["episode_index"]
        start_of = np.r_[0, np.flatnonzero(ep[1:] != ep[:-1]) + 1]
        self.end = np.repeat(np.r_[start_of[1:], len(ep)], np.diff(np.r_[start_of, len(ep)]))  # exclusive
        self.actions = torch.from_numpy(a)
        self.ts = torch.from_numpy(data["frame_index"] / np.maximum(data["episode_length"] - 1, 1)).float()
        self.seq_len = seq_len
        self.g = torch.Generator().manual_seed(seed)

    def sample(self, batch: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        starts = torch.randint(0, len(self.actions), (batch,), generator=self.g)
        idx = starts[:, None] + torch.arange(self.seq_len)[None]
        end = torch.from_numpy(self.end)[starts][:, None]
        pad = idx >= end
        idx = torch.minimum(idx, end - 1)
        return self.actions[idx], self.ts[idx], pad


# -- tokenizers ---------------------------------------------------------------------------------------
def train_standalone(tok, data: dict, steps: int, batch: int, seq_len: int, seed: int) -> dict:
    """Train ``tok`` on its own loss; returns the last step's metrics and the time taken."""
    sampler = WindowSampler(data, seq_len, seed)
    opt = torch.optim.AdamW([p for p in tok.parameters() if p.requires_grad], lr=1e-3, weight_decay=1e-4)
    tok.train()
    t0 = time.perf_counter()
    for _ in range(steps):
        acts, ts, pad = sampler.sample(batch)
        out = tok(acts, ts, action_is_pad=pad)
        opt.zero_grad(set_to_none=True)
        out.loss.backward()
        opt.step()
    return {"train_seconds": time.perf_counter() - t0, "last_loss": float(out.loss.detach()),
            "last_metrics": out.metrics}


def build_standalone(name: str, data: dict, args: argparse.Namespace) -> tuple[object, dict]:
    torch.manual_seed(args.seed)
    tok = make_tokenizer(TokenizerConfig.get_choice_class(name)(action_dim=data["actions"].shape[1]))
    info: dict = {"mode": "standalone"}
    if tok.requires_fit:
        tok.fit(torch.from_numpy(data["actions"]), torch.from_numpy(data["episode_index"]))
    if tok.config.trained_by_policy:
        info["scored"] = ("fitted, embedding as initialised" if tok.requires_fit else "encoder as initialised")
        info["why"] = "only a policy's loss trains this embedding"
    else:
        info.update(train_standalone(tok, data, args.steps, args.batch, args.seq_len, args.seed))
        info["scored"] = f"trained {args.steps} steps on its own losses"
    return tok, info


def load_from_checkpoint(path: Path) -> tuple[object, dict]:
    """Tokenizer of a policy checkpoint (:func:`lerobot_histat.tokenizers.checkpoint.load_policy_tokenizer`)."""
    try:
        tok, prefix = load_policy_tokenizer(path)
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(f"--checkpoint {e}") from None
    return tok, {"mode": "checkpoint", "checkpoint": str(path), "state_prefix": prefix,
                 "scored": "tokenizer of the trained policy"}


# -- report -------------------------------------------------------------------------------------------
def markdown(rows: list[dict], ref: float, meta: dict) -> str:
    lines = [
        "# Latent smoothness (least-energy score, lower is smoother)",
        "",
        f"{meta['n']} consecutive actions of `{meta['repo_id']}` ({meta['segments']} episodes, not bridged), "
        "normalised with the dataset's mean/std; score of `tokenizer.encode` embeddings "
        "(`lerobot_histat.metrics.smoothness`). The paper's numbers are on RoboCasa with a formula it "
        "does not give: compare the order, not the values.",
        "",
        "| tokenizer | ours (normalised) | LipVQ-VAE form (sum, unnormalised) | paper | distinct embeddings | scored |",
        "|---|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        paper = "" if r.get("paper") is None else f"{r['paper']:.2f}"
        lines.append(f"| {r['label']} | {r['smoothness']:.3f} | {r['smoothness_lipvq_form']:.4g} | {paper} | "
                     f"{r['distinct_embeddings']} | {r['scored']} |")
    lines += [f"| (normalised actions themselves) | {ref:.3f} | | | | reference |", "",
              f"Command: `{meta['command']}`; {meta['settings']}.", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", type=Path, default=REPO / "outputs/exp/data/pick60")
    ap.add_argument("--repo-id", default="local/pick60")
    ap.add_argument("--n", type=int, default=500, help="consecutive actions scored (from the first episode)")
    ap.add_argument("--steps", type=int, default=1000, help="standalone training steps per learned tokenizer")
    ap.add_argument("--batch", type=int, default=64, help="windows per training step")
    ap.add_argument("--seq-len", type=int, default=16, help="actions per training window (the policy's chunk)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--tokenizers", nargs="*", default=ORDER, help=f"subset of {ORDER} (default mode)")
    ap.add_argument("--checkpoint", action="append", default=[], metavar="NAME=PATH",
                    help="score the tokenizer of a trained policy checkpoint instead (repeatable)")
    ap.add_argument("--out", type=Path, default=None,
                    help="JSON path (default results/smoothness.json, or results/smoothness_checkpoints.json); "
                    "the markdown table goes next to it")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("lerobot_histat").setLevel(logging.WARNING)
    unknown = [t for t in args.tokenizers if t not in REGISTRY]
    if unknown:
        ap.error(f"unknown tokenizers {unknown}; registered: {sorted(REGISTRY)}")
    checkpoints = []
    for spec in args.checkpoint:
        name, sep, path = spec.partition("=")
        if not sep or not name or not path:
            ap.error(f"--checkpoint takes NAME=PATH, got {spec!r}")
        checkpoints.append((name, Path(path)))
    if min(args.n, args.batch, args.seq_len, args.threads) < 1 or args.steps < 0:
        ap.error("--n, --batch, --seq-len and --threads must be >= 1, --steps >= 0")
    out = args.out or REPO / "results" / ("smoothness_checkpoints.json" if checkpoints else "smoothness.json")
    torch.set_num_threads(args.threads)

    t_start = time.perf_counter()
    data = load_actions(args.root, args.repo_id)
    n = min(args.n, len(data["actions"]))
    ep_scored = data["episode_index"][:n]
    segments = int(len(np.unique(ep_scored)))
    ref = least_energy_smoothness(torch.from_numpy(data["actions"][:n]), torch.from_numpy(ep_scored))

    rows = []
    jobs = ([(name, lambda p=p: load_from_checkpoint(p)) for name, p in checkpoints] if checkpoints else
            [(name, lambda name=name: build_standalone(name, data, args)) for name in args.tokenizers])
    for label, build in jobs:
        logger.info("%s: building", label)
        tok, info = build()
        kind = tok.config.type
        scores = score_tokenizer(tok, data, n)
        s = scores["least_energy"]
        rows.append({"label": label if checkpoints else LABELS[kind], "type": kind, "smoothness": s,
                     "smoothness_lipvq_form": scores["lipvq"], "paper": PAPER.get(kind),
                     "distinct_embeddings": scores["distinct_latents"], "embedding_dim": tok.embedding_dim, **info})
        logger.info("%s: smoothness %.4f", label, s)

    settings = (f"standalone training: {args.steps} steps, batch {args.batch} x {args.seq_len} actions, AdamW "
                f"lr 1e-3 wd 1e-4, seed {args.seed}, {args.threads} torch thread(s)" if not checkpoints
                else "tokenizers loaded from policy checkpoints")
    meta = {"n": n, "repo_id": args.repo_id, "segments": segments,
            "command": " ".join([Path(sys.executable).name, *sys.argv]), "settings": settings}
    print(f"\n{'tokenizer':<12} {'ours':>8} {'paper':>7} {'distinct':>9}  scored")
    for r in rows:
        paper = "" if r["paper"] is None else f"{r['paper']:.2f}"
        print(f"{r['label']:<12} {r['smoothness']:>8.3f} {paper:>7} {r['distinct_embeddings']:>9}  {r['scored']}")
    print(f"{'(actions)':<12} {ref:>8.3f} {'':>7} {'':>9}  the normalised actions themselves")

    result = {
        "benchmark": "smoothness_table",
        "command": meta["command"],
        "machine": {"cpu_model": cpu_model(platform.processor() or "unknown"), "cpu_count": os.cpu_count(),
                    "torch_threads": torch.get_num_threads(), "torch_version": torch.__version__,
                    "load_average_1_5_15min": list(os.getloadavg()),
                    "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())},
        "dataset": {"root": str(args.root), "repo_id": args.repo_id, "frames": int(len(data["actions"])),
                    "episodes": data["n_episodes"], "fps": data["fps"], "normalisation": "dataset mean/std"},
        "scored": {"n_actions": n, "episodes": segments, "first_episode": int(ep_scored[0]),
                   "last_episode": int(ep_scored[-1])},
        "settings": {"steps": args.steps, "batch": args.batch, "seq_len": args.seq_len, "seed": args.seed,
                     "optimizer": "AdamW(lr=1e-3, weight_decay=1e-4)", "mode": "checkpoint" if checkpoints
                     else "standalone"},
        "metric": "smoothness: lerobot_histat.metrics.least_energy_smoothness: sum ||z[t+1] - 2 z[t] + z[t-1]||^2 / "
                  "sum ||z[t] - mean(z)||^2 per episode; 0 = straight constant-speed path, <= 16. "
                  "smoothness_lipvq_form: lipvq_smoothness, the numerator alone (LipVQ-VAE's smoothness.py)",
        "reference_actions_smoothness": ref,
        "paper": {"dataset": "RoboCasa, 500 action latents", "values": PAPER},
        "tokenizers": rows,
        "total_seconds": time.perf_counter() - t_start,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2))
    tmp.replace(out)  # atomic: an interrupted run never leaves a half-written result
    out.with_suffix(".md").write_text(markdown(rows, ref, meta))
    print(f"\nwrote {out} and {out.with_suffix('.md')} ({result['total_seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
