"""Where does the policy look? The attention of a CubeToZone rollout's decision token on the prompt's objects.

For an ``icrt_histat`` checkpoint with entity observation tokens (``--policy.observation_tokens=entities``),
at every decoder call of a rollout the step's last observation token (the one the action head reads) attends
over the prompt's tokens and the current step's tokens. This script rolls the checkpoint out with the right
prompt on trained and held-out pairs and reports, per decoder layer (averaged over heads):

- ``now_cube`` / ``now_zone``: of the attention on the current step's cube tokens, the share on the cube the
  prompt names (chance 1/3); the same for the zones;
- ``prompt_cube`` / ``prompt_zone``: the same over the prompt's frames (attention on the named cube's tokens
  in the demonstration, among all cube tokens of the demonstration).

Each figure is a mean over decoder calls, then over episodes, with the episodes' spread. This is evidence
that the policy reads the prompt's objects, beside its success rate. Validation seeds by default.

    python benchmarks/icl_attention.py --checkpoint outputs/icl_general/train/checkpoints/last/pretrained_model \
        --prompt_root outputs/icl_general/data/prompts --episodes 10 --out results/icl/attention_validation.json
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import sys
import time
from pathlib import Path

import numpy as np

from lerobot_histat.bench.loading import load_for_eval
from lerobot_histat.envs.families.cube_to_zone import CUBE_TO_ZONE
from lerobot_histat.metrics.prompt_following import family_env_config, run_prompted_episodes
from lerobot_histat.policies.entity_tokens import EntityLayout
from lerobot_histat.suite.provenance import git_state


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--prompt_root", required=True)
    p.add_argument("--prompt_repo_id", default="local/icl_prompts")
    p.add_argument("--episodes", type=int, default=10, help="episodes per pair")
    p.add_argument("--pairs", default="all", help="'all' (the six trained and three held-out pairs) or a comma list")
    p.add_argument("--seeds", choices=("test", "validation"), default="validation")
    p.add_argument("--out", default="results/icl/attention_validation.json")
    return p.parse_args(argv)


class AttentionRecorder:
    """Wraps ``policy.select_action``: after each call that ran the decoder, the attention of its last token in
    every layer ``(B, H, keys)`` and the number of keys that belong to the prompt."""

    def __init__(self, policy):
        self.policy, self.calls, self.batch = policy, [], -1
        self.attn = [b.attn for b in policy.inference_model.decoder.blocks]
        self._select, self._reset = policy.select_action, policy.reset
        policy.select_action, policy.reset = self, self.reset

    def reset(self):  # run_prompted_episodes resets the policy once per batch of envs
        self.batch += 1
        self._reset()

    def __call__(self, batch, **kw):
        for a in self.attn:
            a.keep_attention, a.last_attention = True, None
        out = self._select(batch, **kw)
        if self.attn[0].last_attention is not None:
            ctx = self.policy.context
            self.calls.append((self.batch, [a.last_attention.float().numpy() for a in self.attn], ctx._prefix_len))
        return out

    def close(self):
        for a in self.attn:
            a.keep_attention, a.last_attention = False, None
        self.policy.select_action, self.policy.reset = self._select, self._reset


def shares(att: np.ndarray, prompt_len: int, S: int, slots: dict[str, int], cube: str, zone: str, cubes, zones):
    """One layer's attention ``(keys,)`` (head mean) -> the four shares of the module docstring."""
    n_keys = att.shape[0]
    now = att[n_keys - (S - 1):]  # the current step's observation tokens (the last one is the reader itself)
    prompt = att[:prompt_len].reshape(-1, S)  # (prompt steps, slots)

    def share(x, names, named):
        tot = sum(x[..., slots[n]].sum() for n in names)
        return float(x[..., slots[named]].sum() / tot) if tot > 0 else float("nan")

    return {"now_cube": share(now, cubes, cube), "now_zone": share(now, zones, zone),
            "prompt_cube": share(prompt, cubes, cube), "prompt_zone": share(prompt, zones, zone)}


def main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    a = parse_args(argv)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    policy, pre, post = load_for_eval(a.checkpoint)
    if policy.config.observation_tokens != "entities":
        raise SystemExit(f"{a.checkpoint} reads one token per step (observation_tokens="
                         f"{policy.config.observation_tokens!r}); this analysis needs entity tokens")
    layout = EntityLayout.from_config(policy.config.entity_layout)
    slots = {e.name: j for j, e in enumerate(layout.entities)}
    cubes, zones = list(CUBE_TO_ZONE.cubes), list(CUBE_TO_ZONE.zones)
    missing = [n for n in cubes + zones if n not in slots]
    if missing:
        raise SystemExit(f"the checkpoint's entities {list(slots)} do not include {missing}")
    S = policy.inference_model.tokens_per_step
    prompt_ds = LeRobotDataset(a.prompt_repo_id, root=a.prompt_root)
    policy.use_prompts(prompt_ds, episodes=list(range(prompt_ds.meta.total_episodes)))
    policy.config.prompt_sampling = "random"
    trained = {v.task for v in CUBE_TO_ZONE.train}
    variants = [*CUBE_TO_ZONE.train, *CUBE_TO_ZONE.held_out] if a.pairs == "all" else [
        CUBE_TO_ZONE.variants[t] for t in a.pairs.split(",")]
    rows, t0 = [], time.time()
    batch = min(10, a.episodes)  # envs per batch: run_prompted_episodes' batches are rows of the recorded calls
    for v in variants:
        held = v.task not in trained
        k = (CUBE_TO_ZONE.held_out if held else CUBE_TO_ZONE.train).index(v)
        seeds = CUBE_TO_ZONE.rollout_seeds(a.seeds, held, k, a.episodes)
        rec = AttentionRecorder(policy)
        try:
            outcomes = run_prompted_episodes(policy, pre, post, family_env_config(), v.task, seeds, v.task,
                                             batch_size=batch)
        finally:
            rec.close()
        # per episode (env row b of batch i), per layer: the shares of each decoder call
        per_ep: dict[int, list] = {}
        for i, layers, plen in rec.calls:
            for b in range(layers[0].shape[0]):
                per_ep.setdefault(i * batch + b, []).append(
                    [shares(layer[b].mean(0), plen, S, slots, v.cube, v.zone, cubes, zones) for layer in layers])
        for ep, calls in sorted(per_ep.items()):
            if ep >= len(outcomes):
                continue
            n_layers = len(calls[0])
            rows.append({"task": v.task, "held_out": held, "seed": seeds[ep], "success": outcomes[ep].did_env_task,
                         "decoder_calls": len(calls),
                         "layers": [{key: float(np.nanmean([c[li][key] for c in calls]))
                                     for key in ("now_cube", "now_zone", "prompt_cube", "prompt_zone")}
                                    for li in range(n_layers)]})
        logging.info("%s: %d episodes, %d decoder calls (%.0f s)", v.task, len(outcomes), len(rec.calls),
                     time.time() - t0)
    summary = {}
    for col, held in (("trained", False), ("held_out", True)):
        sel = [r for r in rows if r["held_out"] == held]
        if not sel:
            continue
        n_layers = len(sel[0]["layers"])
        summary[col] = {"episodes": len(sel), "layers": [
            {key: {"mean": float(np.nanmean([r["layers"][li][key] for r in sel])),
                   "std": float(np.nanstd([r["layers"][li][key] for r in sel]))}
             for key in ("now_cube", "now_zone", "prompt_cube", "prompt_zone")} for li in range(n_layers)]}
    out = {"checkpoint": a.checkpoint, "prompt_root": a.prompt_root, "seeds": a.seeds, "chance": 1 / 3,
           "command": "python benchmarks/icl_attention.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "git": git_state(), "machine": platform.node(), "seconds": round(time.time() - t0, 1),
           "summary": summary, "episodes": rows}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))
    for col, s in summary.items():
        print(f"{col} ({s['episodes']} episodes): share of attention on the prompt's objects, chance 0.33")
        print("| layer | now: named cube | now: named zone | prompt: named cube | prompt: named zone |")
        print("|---|---|---|---|---|")
        for li, layer in enumerate(s["layers"]):
            print(f"| {li} | " + " | ".join(f"{layer[k]['mean']:.2f} +- {layer[k]['std']:.2f}" for k in
                                            ("now_cube", "now_zone", "prompt_cube", "prompt_zone")) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
