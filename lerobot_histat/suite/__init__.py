"""The paper's comparisons, rerun end to end: ``lerobot-histat-suite --profile tiny|cpu|gpu``.

- :mod:`.profiles`: the budgets (demonstrations, steps, batch, evaluation episodes, training seeds);
- :mod:`.plan`: the configurations of each table and the runs they need (one run = one configuration,
  one task, one training seed);
- :mod:`.lerobot_cli`: running LeRobot's CLIs (and our recorder) and reading their results from files;
- :mod:`.runner`: records each task's data once, trains with ``lerobot-train``, evaluates with
  ``lerobot-eval`` on test seeds, and writes one JSON per run (a run with its JSON is never redone);
- :mod:`.report`: markdown tables, the plot and the smoothness of the trained tokenizers;
- :mod:`.cli`: the command line.
"""
