"""Is CubeToZone learnable from its state at all, when the policy is TOLD the pair? A probe outside ICRT.

Trains small single-step state policies on the oracle dataset (the pair's one-hots in
``observation.environment_state``; ``benchmarks/icl_oracle_data.py``) in a plain PyTorch loop, many times more
samples per second than ``lerobot-train`` gives ICRT on this CPU:

- ``flat``: an MLP over the whole state;
- ``readout``: the same MLP plus one cross-attention readout over per-object tokens (each cube's pose and
  gripper offset, each zone's centre and offset; taken from the feature names), which can pick the named
  object's features by attention instead of gating them through an MLP;
- ``pointer``: a softmax over the three cubes and one over the three zones, and the picked object's own
  features (exactly: the argmax, straight-through) beside the trunk's state, one hidden layer after them;
  trained by the action loss only. ``pointer_mix``: the pick as a latent variable (a mixture likelihood over
  the nine hypotheses). ``pointer_ce``: ``pointer`` whose pick is also trained to name the pair's cube and zone
  (cross-entropy: icrt_histat's ``object_pointer_label_weight``); ``pointer_ce_deep``: with three hidden
  layers after the picked features, as icrt_histat's ``ObjectPointer`` + head
  (``lerobot_histat/policies/object_pointer.py``). Their curves also report how often the pick is right.

``--named`` instead appends the named cube's and zone's features to every input (the selection solved by
hand): what a policy could reach if it picked the right objects.

It reports the held-out-episode L1, how often the predicted motion points at the named cube on the approach
(frames with the gripper open and more than 3 cm from every cube), and closed-loop rollouts on validation
seeds: whether and where the gripper first closes (nearest cube, distance to the named one) and env success.
Validation seeds only (``lerobot_histat.seeds``): a tool for choosing what to try, not for reporting.

Two knobs separate what ICRT's training differs in: ``--history K`` also feeds the last K steps' state changes
and actions (ICRT reads its past steps; a single frame cannot tell how long the gripper has been closed), and
``--windows E`` draws each batch as E episodes x ``batch_size / E`` consecutive frames (ICRT's query windows:
the same frames per batch from fewer scene layouts). Closed-loop rows also say whether the named cube was
lifted and how far from the named zone it ended.

    python benchmarks/icl_learnability_probe.py --root outputs/icl2/data/train_oracle \\
        --steps 6000 --per_pair 3 --out results/icl/learnability_probe.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from lerobot_histat.bench.machine import machine_line
from lerobot_histat.envs.families.cube_to_zone import CUBE_TO_ZONE
from lerobot_histat.envs.maniskill import state_block
from lerobot_histat.metrics.prompt_following import family_env_config, named_cube_to_zone_cm
from lerobot_histat.policies.object_pointer import resolve_groups

CUBES, ZONES = CUBE_TO_ZONE.cubes, CUBE_TO_ZONE.zones


def load_frames(root: Path) -> dict:
    import pandas as pd

    info = json.loads((root / "meta" / "info.json").read_text())
    names = info["features"]["observation.environment_state"]["names"]
    if not any(n.startswith("task_cube_") for n in names):
        raise SystemExit(f"{root} has no task one-hots in observation.environment_state: record the oracle dataset "
                         "(benchmarks/icl_oracle_data.py or --env.task_in_state=true)")
    df = pd.concat([pd.read_parquet(f) for f in sorted((root / "data").rglob("*.parquet"))])
    state = np.stack(df["observation.state"].to_numpy()).astype(np.float32)
    env = np.stack(df["observation.environment_state"].to_numpy()).astype(np.float32)
    return {"names": names, "x": np.concatenate([state, env], 1), "env": env, "state_dim": state.shape[1],
            "action": np.stack(df["action"].to_numpy()).astype(np.float32),
            "episode": df["episode_index"].to_numpy(), "frame": df["frame_index"].to_numpy()}


def with_history(x: np.ndarray, a: np.ndarray, episode: np.ndarray, frame: np.ndarray, k: int) -> np.ndarray:
    """Append, for each of the last ``k`` steps, the state change since then and the action taken then
    (zeros before the episode's start): the phase (how long the gripper has been closed) a single frame hides."""
    if k == 0:
        return x
    parts = [x]
    for j in range(1, k + 1):
        prev = np.roll(x, j, 0), np.roll(a, j, 0)
        valid = (frame >= j)[:, None] & (np.roll(episode, j) == episode)[:, None]
        parts += [np.where(valid, prev[0] - x, 0.0), np.where(valid, prev[1], 0.0)]
    return np.concatenate(parts, 1).astype(np.float32)


class History:
    """The rollout-side twin of :func:`with_history`."""

    def __init__(self, k: int, action_dim: int):
        self.k, self.action_dim, self.xs, self.actions = k, action_dim, [], []

    def features(self, x: np.ndarray) -> np.ndarray:
        parts = [x]
        for j in range(1, self.k + 1):
            if j <= len(self.xs):
                parts += [self.xs[-j] - x, self.actions[-j]]
            else:
                parts += [np.zeros_like(x), np.zeros(self.action_dim)]
        return np.concatenate(parts).astype(np.float32)

    def push(self, x: np.ndarray, action: np.ndarray) -> None:
        self.xs.append(x)
        self.actions.append(action.astype(np.float32))


def named_features(names: list[str], offset: int):
    """A function appending the NAMED cube's and zone's features (selected by the task one-hots) to each row:
    the goal-relative observation a policy would have if selecting the pair's objects were solved; separates
    "which object" from "how to act on it"."""
    hot_c = [offset + names.index(f"task_cube_{c}") for c in CUBES]
    hot_z = [offset + names.index(f"task_zone_{z}") for z in ZONES]
    cube_idx, zone_idx = object_groups(names, offset)

    def append(x: np.ndarray) -> np.ndarray:
        c, z = x[:, hot_c].argmax(1), x[:, hot_z].argmax(1)
        rows = np.arange(len(x))[:, None]
        return np.concatenate([x, x[rows, cube_idx[c]], x[rows, zone_idx[z]]], 1).astype(np.float32)
    return append


def mlp(*dims: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(dims[:-1], dims[1:]):
        layers += [nn.Linear(a, b), nn.GELU()]
    return nn.Sequential(*layers[:-1])


class Flat(nn.Module):
    def __init__(self, d_in: int, d_out: int):
        super().__init__()
        self.net = mlp(d_in, 512, 512, 512, d_out)

    def forward(self, x):
        return self.net(x)


class Readout(nn.Module):
    """MLP trunk + one attention readout over object tokens (indices into the input vector, zero-padded)."""

    def __init__(self, d_in: int, d_out: int, objects: list[list[int]], d: int = 128, heads: int = 4):
        super().__init__()
        width = max(map(len, objects))
        index = torch.zeros(len(objects), width, dtype=torch.long)
        mask = torch.zeros(len(objects), width)
        for k, ii in enumerate(objects):
            index[k, : len(ii)], mask[k, : len(ii)] = torch.tensor(ii), 1.0
        self.register_buffer("index", index)
        self.register_buffer("mask", mask)
        self.trunk, self.obj = mlp(d_in, 512, 512), mlp(width, 128, d)
        self.identity = nn.Parameter(0.1 * torch.randn(len(objects), d))
        self.query = nn.Linear(512, d)
        self.attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.out = mlp(512 + d, 512, d_out)

    def forward(self, x):
        h = self.trunk(x)
        tokens = self.obj(x[:, self.index] * self.mask) + self.identity
        v, _ = self.attn(self.query(h)[:, None], tokens, tokens)
        return self.out(torch.cat([h, v[:, 0]], -1))


class Pointer(nn.Module):
    """MLP trunk that POINTS: a softmax over the three cubes and one over the three zones, and the pointed-at
    object's own input features (a weighted sum of the raw, normalised features) go to the output MLP beside the
    trunk's state. A differentiable ``--named``: the selection is learnt, the features stay exact."""

    def __init__(self, d_in: int, d_out: int, groups: list[np.ndarray], out_hidden: int = 1):
        super().__init__()
        self.groups = [torch.as_tensor(g) for g in groups]  # each (members, features) input indices
        self.trunk = mlp(d_in, 512, 512)
        self.logits = nn.ModuleList(nn.Linear(512, len(g)) for g in groups)
        self.out = mlp(512 + sum(g.shape[1] for g in groups), *[512] * out_hidden, d_out)

    def forward(self, x):
        h = self.trunk(x)
        picked = []
        for head, g in zip(self.logits, self.groups):
            soft = head(h).softmax(-1)
            w = nn.functional.one_hot(soft.argmax(-1), soft.shape[-1]).to(soft.dtype) + soft - soft.detach()
            picked.append((w[..., None] * x[:, g]).sum(1))  # exactly the argmax's features (straight-through)
        return self.out(torch.cat([h, *picked], -1))


class PointerMix(nn.Module):
    """The pointer as a latent variable: the output MLP proposes an action for EACH (cube, zone) hypothesis
    from that pair's own features, and training maximises the mixture likelihood
    ``sum_cz w_c w_z exp(-L1_cz / tau)``, so the pointer learns from how well each hypothesis explains the
    demonstrated action (an E-step), not only through a blurred average of the members. Acts on the most
    probable hypothesis."""

    def __init__(self, d_in: int, d_out: int, groups: list[np.ndarray], tau: float = 0.1):
        super().__init__()
        self.groups, self.tau = [torch.as_tensor(g) for g in groups], tau
        self.trunk = mlp(d_in, 512, 512)
        self.logits = nn.ModuleList(nn.Linear(512, len(g)) for g in groups)
        self.out = mlp(512 + sum(g.shape[1] for g in groups), 512, d_out)

    def hypotheses(self, x):
        h = self.trunk(x)
        logw = [head(h).log_softmax(-1) for head in self.logits]  # (B, 3) each
        (gc, gz), (lc, lz) = self.groups, logw
        xc, xz = x[:, gc], x[:, gz]  # (B, 3, Fc), (B, 3, Fz)
        nc, nz = len(gc), len(gz)
        inp = torch.cat([h[:, None, None].expand(-1, nc, nz, -1), xc[:, :, None].expand(-1, -1, nz, -1),
                         xz[:, None].expand(-1, nc, -1, -1)], -1)
        return self.out(inp).flatten(1, 2), (lc[:, :, None] + lz[:, None]).flatten(1)  # (B, 9, A), (B, 9)

    def loss(self, x, a):
        pred, logw = self.hypotheses(x)
        l1 = (pred - a[:, None]).abs().mean(-1)
        return -(logw - l1 / self.tau).logsumexp(-1).mean() * self.tau

    def forward(self, x):
        pred, logw = self.hypotheses(x)
        return pred[torch.arange(len(x)), logw.argmax(-1)]


def object_groups(names: list[str], offset: int) -> list[np.ndarray]:
    """(members, features) input indices of the cube group and the zone group (pose/centre + gripper offset),
    resolved as icrt_histat's object pointer resolves them."""
    return [offset + np.array(g) for g in resolve_groups(CUBE_TO_ZONE.object_groups, names)]


def objects_of(names: list[str], offset: int) -> list[list[int]]:
    """Per cube/zone: the input indices whose feature name mentions it (pose/centre and gripper offset)."""
    return [[offset + i for i, n in enumerate(names) if f"{o}_" in n and not n.startswith("task_")]
            for o in [f"{c}_cube" for c in CUBES] + [f"{z}_zone" for z in ZONES]]


def train(kind: str, data: dict, steps: int, batch: int, seed: int, history: int = 0,
          windows: int = 0, named: bool = False) -> tuple[nn.Module, dict, list]:
    torch.manual_seed(seed)
    a, val = data["action"], data["episode"] % 10 == 0
    x = named_features(data["names"], data["state_dim"])(data["x"]) if named else data["x"]
    x = with_history(x, a, data["episode"], data["frame"], history)
    stats = {"mu": x[~val].mean(0), "sd": x[~val].std(0) + 1e-6, "amu": a[~val].mean(0), "asd": a[~val].std(0) + 1e-6}
    xn, an = torch.tensor((x - stats["mu"]) / stats["sd"]), torch.tensor((a - stats["amu"]) / stats["asd"])
    if kind == "flat":
        model = Flat(x.shape[1], a.shape[1])
    elif kind in ("pointer", "pointer_ce", "pointer_ce_deep"):
        model = Pointer(x.shape[1], a.shape[1], object_groups(data["names"], data["state_dim"]),
                        out_hidden=3 if kind.endswith("_deep") else 1)
    elif kind == "pointer_mix":  # trunk/logits as Pointer's, so the pointer diagnostics apply
        model = PointerMix(x.shape[1], a.shape[1], object_groups(data["names"], data["state_dim"]))
    else:
        model = Readout(x.shape[1], a.shape[1], objects_of(data["names"], data["state_dim"]))
    opt = torch.optim.AdamW(model.parameters(), 1e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    tr, va = np.nonzero(~val)[0], np.nonzero(val)[0]
    # approach frames of held-out episodes: gripper open, > 3 cm (xy) from every cube, moving
    names = data["names"]
    offsets = np.stack([data["env"][:, [names.index(f"tcp_to_{c}_cube_{ax}") for ax in "xy"]] for c in CUBES], 1)
    target = data["env"][:, [names.index(f"task_cube_{c}") for c in CUBES]].argmax(1)
    approach = val & (np.linalg.norm(offsets, axis=-1).min(1) > 0.03) & (a[:, -1] > 0) & (np.abs(a[:, :2]).sum(1) > 0.1)
    ap = np.isin(va, np.nonzero(approach)[0])

    # carry frames of held-out episodes: the named cube held up (> 4 cm), gripper closed, moving, > 3 cm from
    # the named zone; the offsets are from the named cube to each zone
    env, rows = data["env"], np.arange(len(a))
    cube_xyz = np.stack([env[:, [names.index(f"{c}_cube_pose_{ax}") for ax in "xyz"]] for c in CUBES], 1)[rows, target]
    zone_xy = np.stack([env[:, [names.index(f"{z}_zone_pos_{ax}") for ax in "xy"]] for z in ZONES], 1)
    to_zones = zone_xy - cube_xyz[:, None, :2]
    zone_target = env[:, [names.index(f"task_zone_{z}") for z in ZONES]].argmax(1)
    carry = (val & (cube_xyz[:, 2] > 0.04) & (a[:, -1] < 0) & (np.abs(a[:, :2]).sum(1) > 0.1)
             & (np.linalg.norm(to_zones[rows, zone_target], axis=-1) > 0.03))
    ca = np.isin(va, np.nonzero(carry)[0])

    def points_at(move: np.ndarray, off: np.ndarray, want: np.ndarray) -> float:
        norms = np.linalg.norm(move, axis=-1)[:, None] * np.linalg.norm(off, axis=-1)
        cos = (move[:, None] * off).sum(-1) / (norms + 1e-9)
        return float((cos.argmax(1) == want).mean()) if len(want) else float("nan")

    def points_at_target(pred_norm: np.ndarray) -> float:
        move = pred_norm[ap, :2] * stats["asd"][:2] + stats["amu"][:2]
        return points_at(move, offsets[approach], target[approach])

    def carries_to_zone(pred_norm: np.ndarray) -> float:
        move = pred_norm[ca, :2] * stats["asd"][:2] + stats["amu"][:2]
        return points_at(move, to_zones[carry], zone_target[carry])

    expert_carry = points_at(a[carry][:, :2], to_zones[carry], zone_target[carry])  # the demonstrations' own score

    labels = [torch.from_numpy(target).long(), torch.from_numpy(
        data["env"][:, [names.index(f"task_zone_{z}") for z in ZONES]].argmax(1)).long()]
    curve, t0 = [], time.perf_counter()
    # Windowed batches (``windows`` > 0): ``windows`` episodes per batch, ``batch // windows`` consecutive frames
    # of each, as ICRT's query windows; the same frames per batch from fewer layouts.
    starts = {e: np.nonzero(data["episode"] == e)[0] for e in np.unique(data["episode"][~val])}
    episodes = np.array(sorted(starts))
    for step in range(1, steps + 1):
        if windows:
            run = batch // windows
            picked = []
            for e in episodes[np.random.randint(len(episodes), size=windows)]:
                frames = starts[e]
                first = np.random.randint(max(len(frames) - run, 0) + 1)
                picked.append(frames[first: first + run])
            b = torch.from_numpy(np.concatenate(picked))
        else:
            b = torch.from_numpy(tr[np.random.randint(len(tr), size=batch)])
        loss = model.loss(xn[b], an[b]) if hasattr(model, "loss") else (model(xn[b]) - an[b]).abs().mean()
        if kind.startswith("pointer_ce"):  # the pointer also names the pair's cube and zone (icrt_histat's label loss)
            h = model.trunk(xn[b])
            loss = loss + sum(nn.functional.cross_entropy(head(h), t[b]) for head, t in zip(model.logits, labels))
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % max(steps // 6, 1) == 0 or step == steps:
            with torch.no_grad():
                pred = model(xn[va]).numpy()
            curve.append({"step": step, "seconds": round(time.perf_counter() - t0, 1),
                          "val_l1": round(float(np.abs(pred - an[va].numpy()).mean()), 4),
                          "approach_points_at_named_cube": round(points_at_target(pred), 3),
                          "carry_points_at_named_zone": round(carries_to_zone(pred), 3),
                          "expert_carry_points_at_named_zone": round(expert_carry, 3)})
            if hasattr(model, "logits"):  # the pointer's pick on held-out frames vs the pair's cube and zone
                with torch.no_grad():
                    h = model.trunk(xn[va])
                    for name, head, t in zip(("cube", "zone"), model.logits, labels):
                        w = head(h).softmax(-1)
                        curve[-1][f"pointer_{name}_right"] = round(float((w.argmax(-1) == t[va]).float().mean()), 3)
                        curve[-1][f"pointer_{name}_weight_on_named"] = round(
                            float(w[torch.arange(len(va)), t[va]].mean()), 3)
            print(kind, curve[-1], flush=True)
    model.eval()
    return model, stats, curve


def rollouts(model: nn.Module, stats: dict, per_pair: int, history: int = 0, named=None) -> dict:
    """Closed loop on validation seeds of the six trained pairs (``history``: as trained)."""
    rows = []
    for k, v in enumerate(CUBE_TO_ZONE.train):
        cfg = dataclasses.replace(family_env_config(task_in_state=True), task=v.task)
        env = cfg.make_single_env(render_mode=None)
        target = CUBES.index(v.cube)
        for seed in CUBE_TO_ZONE.rollout_seeds("validation", False, k, per_pair):
            obs, _ = env.reset(seed=seed)
            row = {"pair": v.task, "seed": seed, "success": False, "closed_at": None, "named_cube_max_z_cm": 0.0}
            memory = History(history, len(stats["amu"]))
            for t in range(cfg.episode_length):
                raw = np.concatenate([obs["agent_pos"], obs["environment_state"]]).astype(np.float32)
                raw = named(raw[None])[0] if named else raw
                x = memory.features(raw)
                with torch.no_grad():
                    act = model(torch.from_numpy((x - stats["mu"]) / stats["sd"])[None])[0].numpy()
                act = act * stats["asd"] + stats["amu"]
                memory.push(raw, np.clip(act, -1, 1))
                es = obs["environment_state"]
                z_cm = round(100 * float(state_block(es, v.task, f"{v.cube}_cube_pose")[2]), 2)
                if row["named_cube_max_z_cm"] > 4.0 and z_cm < 3.0 and "came_down_at" not in row:
                    # the lifted cube is back on the table: released by the policy (an open command in the last
                    # 3 steps) or slipped; and how far from the named zone
                    row.update(came_down_at=t, released=bool(any(m[-1] > 0 for m in memory.actions[-3:])),
                               came_down_to_zone_cm=named_cube_to_zone_cm(es, v))
                row["named_cube_max_z_cm"] = max(row["named_cube_max_z_cm"], z_cm)
                if act[-1] < 0 and row["closed_at"] is None:
                    d = [float(np.linalg.norm(state_block(es, v.task, f"tcp_to_{c}_cube")[:2])) for c in CUBES]
                    row.update(closed_at=t, nearest_is_named=int(np.argmin(d)) == target,
                               xy_to_named_cm=round(100 * d[target], 2))
                obs, _, term, trunc, info = env.step(np.clip(act, -1, 1))
                if bool(info.get("is_success", False)):
                    row["success"] = True
                    break
                if term or trunc:
                    break
            es = obs["environment_state"]  # where the named cube ended up (why an episode failed)
            row.update(steps=t + 1, final_gripper_open=bool(act[-1] > 0),
                       final_named_cube_z_cm=round(100 * float(state_block(es, v.task, f"{v.cube}_cube_pose")[2]), 2),
                       final_named_cube_to_zone_cm=named_cube_to_zone_cm(es, v))
            rows.append(row)
        env.close()
    closed = [r for r in rows if r["closed_at"] is not None]
    return {"episodes": len(rows), "successes": sum(r["success"] for r in rows), "closed": len(closed),
            "nearest_is_named": sum(r["nearest_is_named"] for r in closed),
            "median_xy_to_named_cm": float(np.median([r["xy_to_named_cm"] for r in closed])) if closed else None,
            "within_1cm": sum(r["xy_to_named_cm"] < 1.0 for r in closed),
            "lifted_named_cube": sum(r["named_cube_max_z_cm"] > 4.0 for r in rows),
            "named_cube_ends_within_3.5cm_of_zone": sum(r["final_named_cube_to_zone_cm"] < 3.5 for r in rows),
            "rows": rows}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", type=Path, required=True, help="the oracle CubeToZone LeRobotDataset")
    p.add_argument("--steps", type=int, default=6000)
    p.add_argument("--batch_size", type=int, default=256)
    p.add_argument("--per_pair", type=int, default=3, help="validation rollouts per trained pair")
    p.add_argument("--models", default="flat,readout")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--history", type=int, default=0,
                   help="also feed the last K steps' state changes and actions (0: a single frame)")
    p.add_argument("--windows", type=int, default=0,
                   help="batches of this many episodes, batch_size/windows consecutive frames each (ICRT's "
                        "query windows); 0: frames drawn independently")
    p.add_argument("--named", action="store_true",
                   help="also feed the named cube's and zone's features (the selection solved: a diagnostic)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1: leaves a core to a job beside it)")
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    data = load_frames(a.root)
    result = {"machine": machine_line(), "command": "python " + " ".join(sys.argv), "frames": len(data["x"]),
              "episodes": int(len(np.unique(data["episode"]))), "models": {}}
    for kind in a.models.split(","):
        model, stats, curve = train(kind, data, a.steps, a.batch_size, a.seed, a.history, a.windows, a.named)
        named = named_features(data["names"], data["state_dim"]) if a.named else None
        closed_loop = rollouts(model, stats, a.per_pair, a.history, named)
        result["models"][kind] = {"curve": curve, "samples_seen": a.steps * a.batch_size, "closed_loop": closed_loop}
        print(kind, {k: v for k, v in closed_loop.items() if k != "rows"}, flush=True)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
