"""What a run JSON records so that it can be re-analysed and re-run elsewhere: the code's git state, and
commands and paths that do not depend on the machine that ran them.

Paths inside the repository are written relative to its root (``outputs/suite/cpu/...``), the console
scripts of the environment by name (``.venv/bin/lerobot-train`` -> ``lerobot-train``); paths outside the
repository (a temporary folder) stay absolute. :func:`repo_path` reads such a path back.
"""

from __future__ import annotations

import functools
import os
import subprocess
from pathlib import Path

__all__ = ["git_state", "portable", "portable_command", "repo_path", "repo_root"]

_PACKAGE_DIR = Path(__file__).resolve().parents[1]


def _git(*args: str, cwd: Path) -> str | None:
    try:
        out = subprocess.run(["git", *args], capture_output=True, text=True, cwd=cwd, timeout=30, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout if out.returncode == 0 else None


@functools.lru_cache(maxsize=1)
def repo_root() -> Path:
    """The git checkout this package runs from (an editable install), else the current directory."""
    top = _git("rev-parse", "--show-toplevel", cwd=_PACKAGE_DIR)
    return Path(top.strip()).resolve() if top and top.strip() else Path.cwd().resolve()


def git_state() -> dict:
    """``{"commit", "dirty", "n_changed", "changed"}`` of the package's checkout: the commit, whether tracked
    or untracked files outside ``results/`` differ from it (the suite's own outputs live there), how many,
    and the first 20 of those paths. ``{"commit": None, ...}`` when the package is not in a git checkout."""
    root = repo_root()
    commit = _git("rev-parse", "HEAD", cwd=root)
    if not commit:
        return {"commit": None, "dirty": None, "n_changed": None, "changed": []}
    status = _git("status", "--porcelain", "--", ".", ":(exclude)results", cwd=root) or ""
    changed = [ln[3:] for ln in status.splitlines() if ln.strip()]
    return {"commit": commit.strip(), "dirty": bool(changed), "n_changed": len(changed), "changed": changed[:20]}


def portable(value: str) -> str:
    """An absolute path inside the repository -> relative to its root; anything else unchanged."""
    if not os.path.isabs(value):
        return value
    try:
        return Path(value).resolve().relative_to(repo_root()).as_posix() or "."
    except ValueError:
        return value


def portable_command(cmd: list[str]) -> list[str]:
    """``cmd`` as a run JSON records it: the program by name when it is a console script of an environment
    (``<venv>/bin/<name>``), every absolute path inside the repository (alone or as ``--key=<path>``)
    relative to the repository root."""
    if not cmd:
        return []
    prog = Path(cmd[0])
    out = [prog.name if prog.parent.name == "bin" else portable(cmd[0])]
    for a in cmd[1:]:
        if a.startswith("--") and "=" in a:
            key, value = a.split("=", 1)
            out.append(f"{key}={portable(value)}")
        else:
            out.append(portable(a))
    return out


def repo_path(value: str | Path) -> Path:
    """A path a run JSON recorded: relative ones are relative to the repository root (where the suite runs
    from), absolute ones are kept."""
    p = Path(value)
    return p if p.is_absolute() else repo_root() / p
