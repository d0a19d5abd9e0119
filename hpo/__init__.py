"""Agents, training, evaluation, Optuna studies, sweeps, storage and the `sec-hpo` CLI."""
