"""Demonstration data: recording with the scripted experts (``recording``; ``record`` is its entry point),
conversion of robomimic/RoboCasa/MimicGen HDF5 files (``convert_hdf5``), and the prompt demonstrations the
in-context policy reads (``prompt_bank``).

Kept import-light on purpose: import the submodule you need.
"""
