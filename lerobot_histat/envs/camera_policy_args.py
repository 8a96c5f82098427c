"""The policy options a camera-only policy needs for one env task, one per line (``examples/demo.sh``
reads them for ``DEMO_OBS=rgb|rgbd``).

``--policy.use_env_state=false`` always; plus ``--policy.env_state_kept=[...]`` where the task's goal is
in the env state but no camera shows it (ManiSkill hides PickCube's goal marker: ``camera_hidden_blocks``
in ``envs/maniskill.py``). No simulator is imported.

    python -m lerobot_histat.envs.camera_policy_args --env.type=maniskill --env.task=PickCube-v1
"""

from __future__ import annotations

import argparse

from lerobot_histat.envs.maniskill import TASKS


def camera_policy_args(env_type: str, task: str) -> list[str]:
    out = ["--policy.use_env_state=false"]
    if env_type == "maniskill":
        if task not in TASKS:
            raise SystemExit(f"unknown ManiSkill task {task!r}; one of {sorted(TASKS)}")
        if TASKS[task].camera_hidden_blocks:
            out.append(f"--policy.env_state_kept=[{','.join(TASKS[task].camera_hidden_blocks)}]")
    elif env_type != "robosuite":  # robosuite's tasks show every object they are judged by
        raise SystemExit(f"--env.type must be maniskill or robosuite, got {env_type!r}")
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--env.type", dest="env_type", required=True)
    ap.add_argument("--env.task", dest="task", required=True)
    a = ap.parse_args(argv)
    print("\n".join(camera_policy_args(a.env_type, a.task)))


if __name__ == "__main__":
    main()
