"""Environment and recording throughput on this machine: steps/s of each env type, frames/s of recording.

For ManiSkill PickCube-v1 and robosuite Lift it measures

* ``step``: env steps per second with random actions (resets included when an episode ends), with
  state observations (the baseline of each env) and with one 64x64 RGB camera;
* ``record``: frames per second of ``lerobot-histat-record``'s loop (scripted expert + env + writing a
  LeRobotDataset, one durable checkpoint per episode), state-only and with the camera stored as the
  recorder's default (mp4 video) and as PNG images; "state, 1 checkpoint" shows what the per-episode
  durability costs (``--checkpoint_every`` = all episodes). Failed attempts count in the time.

Each row's ``ratio`` is its rate divided by the baseline (``step``, state observations) of the same env,
measured in the same run. Every row is run ``--repeats`` times (3; 1 with ``--quick``) and the best rate
is reported (the median and all runs are in the JSON): on a shared machine other jobs only ever slow a
run down, so the best run is the closest to the machine's own speed. The load average is recorded. Prints a table and writes ``results/env_throughput.json``.

    python benchmarks/env_throughput.py            # full
    python benchmarks/env_throughput.py --quick    # fewer steps / episodes (about 3-4 minutes on 2 cores)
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
import traceback
from importlib import metadata
from pathlib import Path

from lerobot_histat.bench.machine import cpu_model

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np  # noqa: E402

CAMERAS = {"maniskill": "base_camera", "robosuite": "agentview"}
TASKS = {"maniskill": "PickCube-v1", "robosuite": "Lift"}


def machine_info() -> dict:
    cpu = cpu_model(platform.processor())
    versions = {}
    for pkg in ("lerobot", "mani-skill", "robosuite", "mujoco", "sapien", "torch", "numpy"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = None
    try:
        import torch

        gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    except Exception:  # noqa: BLE001
        gpu = None
    return {
        "cpu": cpu, "cores": os.cpu_count(), "loadavg_1_5_15min_at_end": list(os.getloadavg()), "platform": platform.platform(), "python": sys.version.split()[0],
        "gpu": gpu, "MUJOCO_GL": os.environ.get("MUJOCO_GL"), "versions": versions,
    }


def env_config(env_type: str, camera: bool, size: int = 64):
    import lerobot_histat.envs  # noqa: F401  (registers the env types)
    from lerobot.envs.configs import EnvConfig

    cls = EnvConfig.get_choice_class(env_type)
    kw = {"task": TASKS[env_type], "obs_type": "pixels_agent_pos" if camera else "state"}
    if camera:
        kw.update(camera_names=[CAMERAS[env_type]], observation_height=size, observation_width=size)
    return cls(**kw)


def measure_steps(env_type: str, camera: bool, n_steps: int) -> dict:
    cfg = env_config(env_type, camera)
    t0 = time.perf_counter()
    env = cfg.make_single_env(render_mode=None)
    env.reset(seed=0)
    make_s = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    low, high = env.action_space.low, env.action_space.high
    for _ in range(3):  # warm-up (JIT, first render)
        env.step(rng.uniform(low, high).astype(np.float32))
    resets = 0
    t0 = time.perf_counter()
    for _ in range(n_steps):
        _, _, term, trunc, _ = env.step(rng.uniform(low, high).astype(np.float32))
        if term or trunc:
            env.reset(seed=int(rng.integers(1 << 30)))
            resets += 1
    dt = time.perf_counter() - t0
    env.close()
    return {"rate": n_steps / dt, "unit": "steps/s", "n": n_steps, "seconds": dt, "resets": resets,
            "make_and_first_reset_s": make_s}


def measure_record(env_type: str, camera: bool, use_videos: bool, n_episodes: int, durable: bool = True) -> dict:
    from lerobot_histat.datasets import recording as rec

    cfg = env_config(env_type, camera)
    with tempfile.TemporaryDirectory() as tmp:
        rcfg = rec.RecordConfig(env=cfg, root=str(Path(tmp) / "ds"), repo_id="local/bench",
                                num_episodes=n_episodes, seed=0, use_videos=use_videos,
                                checkpoint_every=1 if durable else n_episodes)
        reports = rec.record_dataset(rcfg)
    r = reports[0]
    return {"rate": r.frames / r.seconds if r.seconds else 0.0, "unit": "frames/s", "n": r.frames,
            "seconds": r.seconds, "episodes": r.recorded, "attempts": r.attempts}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer steps and episodes")
    ap.add_argument("--env_types", default="robosuite,maniskill")
    ap.add_argument("--out", default="results/env_throughput.json")
    ap.add_argument("--repeats", type=int, default=0,
                    help="runs per row, the best is reported (other jobs slow single runs); default 3, 1 with --quick")
    args = ap.parse_args()
    args.repeats = args.repeats or (1 if args.quick else 3)
    logging.basicConfig(level=logging.WARNING)
    n_steps_state, n_steps_cam, n_eps = (200, 60, 2) if args.quick else (600, 150, 4)

    plan = []
    for env_type in [e.strip() for e in args.env_types.split(",") if e.strip()]:
        plan += [
            (env_type, "step", "state", lambda e=env_type: measure_steps(e, False, n_steps_state)),
            (env_type, "step", "rgb 64x64", lambda e=env_type: measure_steps(e, True, n_steps_cam)),
            (env_type, "record", "state", lambda e=env_type: measure_record(e, False, False, n_eps)),
            (env_type, "record", "state, 1 checkpoint",
             lambda e=env_type: measure_record(e, False, False, n_eps, durable=False)),
            (env_type, "record", "rgb 64x64 video", lambda e=env_type: measure_record(e, True, True, n_eps)),
            (env_type, "record", "rgb 64x64 png", lambda e=env_type: measure_record(e, True, False, n_eps)),
        ]
    load_at_start = list(os.getloadavg())  # other jobs on the machine skew every rate; recorded for context
    rows = []
    baseline: dict[str, float] = {}
    for env_type, mode, obs, fn in plan:
        print(f"... {env_type} {mode} {obs}", file=sys.stderr, flush=True)
        row = {"env": f"{env_type}:{TASKS[env_type]}", "mode": mode, "obs": obs}
        try:
            runs = [fn() for _ in range(args.repeats)]
            best = max(runs, key=lambda r: r["rate"])
            row.update(best)
            row["rates_all_repeats"] = [r["rate"] for r in runs]
            row["rate_median"] = float(np.median(row["rates_all_repeats"]))
        except Exception as e:  # noqa: BLE001  (one env type missing must not hide the others)
            row.update({"rate": None, "error": f"{type(e).__name__}: {e}"})
            traceback.print_exc()
        if mode == "step" and obs == "state" and row.get("rate"):
            baseline[env_type] = row["rate"]
        base = baseline.get(env_type)
        row["ratio_vs_state_step"] = row["rate"] / base if row.get("rate") and base else None
        rows.append(row)

    info = machine_info()
    info["loadavg_1_5_15min_at_start"] = load_at_start
    print(f"\nmachine: {info['cpu']} ({info['cores']} cores), gpu: {info['gpu']}, MUJOCO_GL={info['MUJOCO_GL']}, "
          f"load average at start/end: {load_at_start[0]:.1f} / {info['loadavg_1_5_15min_at_end'][0]:.1f}")
    print(f"{'env':<24} {'mode':<7} {'obs':<20} {'rate':>10} {'unit':<9} {'ratio':>6}  note")
    for r in rows:
        rate = f"{r['rate']:.1f}" if r.get("rate") else "-"
        ratio = f"{r['ratio_vs_state_step']:.3f}" if r.get("ratio_vs_state_step") else "-"
        note = r.get("error", "")[:60] or (f"{r['episodes']} ep / {r['attempts']} attempts" if "episodes" in r else "")
        print(f"{r['env']:<24} {r['mode']:<7} {r['obs']:<20} {rate:>10} {r.get('unit', ''):<9} {ratio:>6}  {note}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"quick": args.quick, "machine": info, "command": " ".join(sys.argv),
                               "baseline": "step with state observations, same env, same run",
                               "repeats": args.repeats, "reported": "best of the repeats",
                               "rows": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
