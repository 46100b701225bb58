"""Hydra entry points: evaluate.py (and, with training, run.py)."""
