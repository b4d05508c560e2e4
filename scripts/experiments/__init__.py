"""Experiment code outside the library packages: the paper reproduction (:mod:`.paper`, its
figures in :mod:`.plots`) and the certified-safety campaign (:mod:`.campaign`).

The thin scripts in ``scripts/`` import these as ``experiments`` (their own folder is on the
path when run); the tests do so through pytest's ``pythonpath = ["scripts"]``.
"""
