"""Demonstration data: recording with the scripted experts (``record``), conversion of HDF5 files
(``convert_hdf5``), and the prompt demonstrations the in-context policy reads (``prompts``).

Kept import-light on purpose: import the submodule you need.
"""
