"""The paper's comparisons, rerun end to end: ``lerobot-histat-suite --profile tiny|cpu|gpu``.

- :mod:`.profiles`: the budgets (demonstrations, steps, batch, evaluation episodes, training seeds);
- :mod:`.plan`: the configurations of each table and the runs they need (one run = one configuration,
  one task, one training seed);
- :mod:`.lerobot_cli`: running LeRobot's CLIs (and our recorder) and reading their results from files;
- :mod:`.runner`: records each task's data once, trains with ``lerobot-train``, evaluates with
  ``lerobot-eval`` on test seeds, and writes one JSON per run (a run with its JSON is never redone), with
  per-episode outcomes, the git state and the training data's fingerprint;
- :mod:`.parallel`: ``--parallel N``, up to N runs at once (data recorded first, once per task);
- :mod:`.provenance`: git state, and commands and paths relative to the repository;
- :mod:`.report`: markdown tables (Fisher's and the paired McNemar test under each), the plot and the
  smoothness of the trained tokenizers, from the run JSONs alone;
- :mod:`.cli`: the command line.
"""
