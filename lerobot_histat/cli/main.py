"""`lerobot-histat`: the command-line front door.

    lerobot-histat info                      what is installed: tokenizers, env types, experts
    lerobot-histat record  [record options]  = lerobot-histat-record (scripted demonstrations -> LeRobotDataset)
    lerobot-histat convert [convert options] = lerobot-histat-convert (robomimic/RoboCasa/MimicGen HDF5 -> LeRobotDataset)
    lerobot-histat experts [options]         success rate of a scripted expert over N seeds
    lerobot-histat train   [lerobot-train options]  lerobot-train with our plugin registered
    lerobot-histat eval    [lerobot-eval options]   lerobot-eval with our plugin registered

Training and evaluation are LeRobot's own commands; `lerobot-train --policy.type=icrt_histat` works
directly because LeRobot discovers this package as a plugin. The aliases here only save typing.
"""

from __future__ import annotations

import importlib
import sys

_SUBCOMMANDS = {
    "record": ("lerobot_histat.datasets.recording.cli", "main"),
    "convert": ("lerobot_histat.datasets.convert_hdf5", "main"),
    "experts": ("lerobot_histat.experts.evaluate", "main"),
    "train": ("lerobot.scripts.lerobot_train", "main"),
    "eval": ("lerobot.scripts.lerobot_eval", "main"),
}


def _info() -> None:
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.configs import EnvConfig

    import lerobot_histat
    from lerobot_histat.tokenizers import REGISTRY

    lerobot_histat.register()
    from lerobot_histat.experts import registered_experts

    print(f"lerobot-histat {lerobot_histat.__version__}")
    print("policy types : " + ", ".join(t for t in PreTrainedConfig.get_known_choices() if "icrt" in t))
    print("tokenizers   : " + ", ".join(sorted(REGISTRY)) + "   (--policy.tokenizer.type=...)")
    print("env types    : " + ", ".join(t for t in EnvConfig.get_known_choices() if t in ("maniskill", "robosuite")))
    print("experts      : " + ", ".join(f"{e}:{t}" for e, t in registered_experts()))


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(__doc__)
        return
    cmd, rest = argv[0], argv[1:]
    if cmd == "info":
        _info()
        return
    if cmd not in _SUBCOMMANDS:
        sys.exit(f"lerobot-histat: unknown command {cmd!r}; choose one of: info, {', '.join(_SUBCOMMANDS)}")
    module, func = _SUBCOMMANDS[cmd]
    # The LeRobot/draccus entry points read sys.argv themselves.
    sys.argv = [f"lerobot-histat {cmd}", *rest]
    getattr(importlib.import_module(module), func)()


if __name__ == "__main__":
    main()
