"""A policy comparison's report (benchmarks/policy_compare.py): which lr each policy keeps, and the markdown table."""

from __future__ import annotations

import shlex

LABELS = {"icrt_histat": "icrt_histat (prompted)", "bc_transformer": "BC-Transformer (no prompt)",
          "act": "act (cVAE)", "act_histat": "act_histat"}


def label(policy: str, tokenizer: str) -> str:
    return LABELS[policy] + (f" + {tokenizer}" if policy != "act" else "")


def choose(runs: list[dict], select: bool) -> dict[str, dict]:
    """Per policy, the run whose lr wins (selection seeds if ``select``, else the main seeds; ties go to
    the first lr of ``--lrs``)."""
    key = "select_successes" if select else "successes"
    best = {}
    for r in runs:
        if r.get(key) is None:
            continue
        if r["policy"] not in best or r[key] > best[r["policy"]][key]:
            best[r["policy"]] = r
    return best


def _pct(k: int | None, n: int | None, interval) -> str:
    if k is None or not n:
        return "- | - | -"
    lo, hi = interval
    return f"{k}/{n} | {100 * k / n:.0f}% | {100 * lo:.0f}-{100 * hi:.0f}%"


def markdown(result: dict) -> str:
    s = result["settings"]
    m = result["machine"]
    select = bool(s["select_episodes"])
    load = ", ".join(f"{x:.1f}" for x in m["load_average_1_5_15min"])
    last_seed = s["start_seed"] + s["eval_episodes"] - 1
    if s.get("train_minutes"):
        budget = (f"the same training budget of {s['train_minutes']:g} min each (updt_s + data_s; steps from "
                  f"a {s['calibration_steps']}-step calibration per policy)")
    else:
        budget = f"{s['steps']} steps each"
    robot = f", robot {s['env_robot']}" if s.get("env_robot") else ""
    lines = [
        "# Policy comparison (`benchmarks/policy_compare.py`)",
        "",
        (f"Dataset `{s['repo_id']}` ({s['root']}); {s['env_type']} `{s['env_task']}`{robot} ({s['obs_type']} "
         f"observations). Training: {budget}, batch {s['batch_size']}, training seed {s['seed']}, "
         f"learning rates {', '.join(f'{x:g}' for x in s['lrs'])} for every policy, {s['parallel']} "
         f"job(s) at once with OMP_NUM_THREADS {s['threads'] or 'unset'}. Evaluation: "
         f"{s['eval_episodes']} episodes on seeds {s['start_seed']}..{last_seed} (the same for every run)."),
        "",
        (f"Machine: {m['cpu']}, {m['cores']} cores, GPU {m['gpu'] or 'none'}, device `{s['device']}`; load "
         f"average {load} at the end; torch {m['torch']}, lerobot {m['lerobot']}, git {m['git']}; finished "
         f"{result['finished_utc']}."),
        "",
        "Per-policy options (before `--common_args` and `--<policy>_args`):",
        "",
    ]
    for policy, opts in s["policy_defaults"].items():
        lines.append(f"- {label(policy, s['tokenizer'])}: `{' '.join(opts)}`")
    if s["common_args"]:
        lines.append(f"- every policy: `{s['common_args']}`")
    lines.append("")

    best = choose(result["runs"], select)
    if select:
        sel_last = s["select_start_seed"] + s["select_episodes"] - 1
        how = (f"each policy's lr chosen on {s['select_episodes']} other episodes (seeds "
               f"{s['select_start_seed']}..{sel_last}), its result shown on the evaluation seeds")
    else:
        how = ("each policy's best lr on the evaluation seeds themselves: optimistic, for every policy alike "
               "(`--select_episodes K` chooses on other seeds)")
    lines += [f"## Result ({how})", "", "| policy | lr | steps | success | rate | 95% Wilson |",
              "|---|---|---|---|---|---|"]
    for policy in s["policies"]:
        r = best.get(policy)
        if r is None:
            lines.append(f"| {label(policy, s['tokenizer'])} | - | - | no finished run | - | - |")
            continue
        lines.append(f"| {label(policy, s['tokenizer'])} | {r['lr']:g} | {r['steps']} | "
                     f"{_pct(r['successes'], r['n_episodes'], r['wilson_95'])} |")

    lines += ["", "## Every run", "",
              "| policy | lr | steps | train compute | success | rate | 95% Wilson | "
              + ("lr-selection success | " if select else "") + "train wall | eval wall |",
              "|---|---|---|---|---|---|---|" + ("---|" if select else "") + "---|---|"]
    for r in result["runs"]:
        mark = " (chosen)" if len(s["lrs"]) > 1 and best.get(r["policy"], {}).get("name") == r["name"] else ""
        compute = f"{r['train_compute_s'] / 60:.1f} min" if r.get("train_compute_s") else "-"
        sel = (f"{r['select_successes']}/{r['select_n_episodes']} | " if r.get("select_successes") is not None
               else "- | ") if select else ""
        walls = " | ".join(f"{r[k] / 60:.1f} min" if r.get(k) is not None else "-"
                           for k in ("train_s", "eval_s"))
        outcome = ("failed | - | -" if r.get("error")
                   else _pct(r["successes"], r["n_episodes"], r["wilson_95"]))
        lines.append(f"| {label(r['policy'], s['tokenizer'])}{mark} | {r['lr']:g} | {r['steps']} | "
                     f"{compute} | {outcome} | {sel}{walls} |")

    if result.get("calibrations"):
        lines += ["", "## Calibration (seconds per training step, log windows after the first)", "",
                  "| policy | s/step | updt_s | data_s | steps for the budget | load before / after |",
                  "|---|---|---|---|---|---|"]
        for c in result["calibrations"].values():
            if c.get("sec_per_step") is None:
                lines.append(f"| {c['policy']} | failed | - | - | - | - |")
                continue
            lines.append(f"| {c['policy']} | {c['sec_per_step']:.3f} | {c['updt_s']:.3f} | "
                         f"{c['data_s']:.3f} | {c['steps']} | "
                         f"{c['load_before'][0]:.1f} / {c['load_after'][0]:.1f} |")
    if result.get("failed"):
        lines += ["", "## Failed", ""]
        lines += [f"- `{f['name']}`: {f['error'].splitlines()[0]}" for f in result["failed"]]
    lines += ["", "## Commands", ""]
    for c in (result.get("calibrations") or {}).values():
        lines += [f"- calibration `{c['policy']}`:", "  ```", f"  {shlex.join(c['cmd'])}", "  ```"]
    for r in result["runs"]:
        cmds = [r["train_cmd"], r["eval_cmd"]] + ([r["select_cmd"]] if r.get("select_cmd") else [])
        lines += [f"- `{r['name']}`:", "  ```", *(f"  {shlex.join(c)}" for c in cmds), "  ```"]
    return "\n".join(lines) + "\n"
