"""Entry point of ``lerobot-histat-record`` (and ``python -m lerobot_histat.datasets.record``).

The recorder itself lives in :mod:`lerobot_histat.datasets.recording` (one module per job); this
module keeps the console script's and ``python -m``'s import path stable.
"""

from lerobot_histat.datasets.recording.cli import main

__all__ = ["main"]

if __name__ == "__main__":
    main()
