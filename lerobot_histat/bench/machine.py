"""The machine a figure came from: every benchmark and suite result records it."""

from __future__ import annotations

import os
import platform
import subprocess
import time
from pathlib import Path

__all__ = ["cpu_features", "cpu_model", "machine_info", "machine_line", "native_bf16"]


def _cpuinfo_lines() -> list[str]:
    try:
        return Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return []


def cpu_model(default: str = "unknown") -> str:
    """The CPU's model name from /proc/cpuinfo (Linux), else ``platform.processor()`` or ``default``."""
    name = next((ln.split(":", 1)[1].strip() for ln in _cpuinfo_lines() if ln.startswith("model name")), None)
    return name or platform.processor() or default


def cpu_features() -> list[str]:
    """The matmul-relevant instruction-set flags of this CPU (AVX*, AMX*, FMA*; from /proc/cpuinfo)."""
    flags = next((ln.split(":", 1)[1].split() for ln in _cpuinfo_lines() if ln.startswith("flags")), [])
    return sorted(f for f in set(flags) if f.startswith(("avx", "amx", "fma")))


def native_bf16() -> bool:
    """Whether this CPU multiplies bfloat16 in hardware (AMX or AVX512-BF16); elsewhere it is emulated."""
    return any(f in cpu_features() for f in ("amx_bf16", "avx512_bf16"))


def machine_line() -> str:
    """``<cpu>, <n> cores; git <rev>; <UTC time>``: the line a results file starts with."""
    rev = _git_revision()
    return (f"{cpu_model('unknown CPU')}, {os.cpu_count()} cores; git {rev or 'unknown'}; "
            f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")


def _git_revision() -> str:
    try:
        return subprocess.run(["git", "describe", "--always", "--dirty"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parent, timeout=10, check=False).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def machine_info() -> dict:
    """The machine as a results JSON records it: CPU, cores, GPU, load, platform and package versions."""
    from importlib import metadata

    try:
        import torch

        torch_version = torch.__version__
        gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    except Exception:  # noqa: BLE001 -- a report without torch still says the rest
        torch_version, gpu = None, None
    return {
        "cpu": cpu_model(platform.processor() or "unknown"), "cores": os.cpu_count(), "gpu": gpu,
        "load_average_1_5_15min": list(os.getloadavg()), "platform": platform.platform(),
        "python": platform.python_version(), "torch": torch_version, "lerobot": metadata.version("lerobot"),
        "git": _git_revision() or "unknown",
    }
