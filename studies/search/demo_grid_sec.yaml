# Study definition: one Optuna HPO study (format: README, "Study definition files") for `sec-hpo study launch studies/search/demo_grid_sec.yaml`.
# `make demo`'s study: SEC-DDPG on the grid at a tiny budget, 2 workers, on SQLite. It shows the
# machinery end to end in about a minute; the numbers mean nothing at this budget.
# Network and batch sizes are fixed small (the search would otherwise draw 4 x 300 critics).
benchmark: grid
method: sec-ddpg
algo: ddpg
budget_steps: 2000
evaluations: 2
trials: 4
workers: 2
seed: 0
search: all
fixed:
  actor_layers: 1
  actor_neurons: 16
  critic_layers: 1
  critic_neurons: 32
  batch_size: 32
  train_freq: 10
  episode_steps: 500
sampler: {name: tpe, startup_trials: 4}
pruner: {name: median, startup_trials: 2, warmup_evaluations: 1}
objective:
  test_case: hpo
  options: {episodes: 2, episode_steps: 500}
