"""``python -m lerobot_histat.datasets.recording [options]`` = ``lerobot-histat-record [options]``."""

from lerobot_histat.datasets.recording.cli import main

main()
