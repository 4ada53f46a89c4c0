"""Experiments that reproduce the paper's tables from the library's parts (each writes a run directory
with its configuration, per-trial records and a markdown + JSON table)."""
