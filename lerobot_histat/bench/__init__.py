"""What the benchmarks (``benchmarks/*.py``, small command-line tools) and the suite share: the machine they ran
on (``machine``), loading a checkpoint as ``lerobot-eval`` does (``loading``), intervals (``stats``). Running
and reading LeRobot's CLIs lives in :mod:`lerobot_histat.suite.lerobot_cli`.

Kept import-light on purpose: import the submodule you need.
"""
