"""Dataset helpers: synthetic multi-task datasets (``synthetic``), the in-context prompt bank
(``prompt_bank``), recording and conversion tools (``record``, ``convert_hdf5``).

Kept import-light on purpose: import the submodule you need, e.g.
``from lerobot_histat.datasets.synthetic import write_synthetic_dataset``.
"""
