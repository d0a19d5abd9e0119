# Study definition: one Optuna HPO study (format: README, "Study definition files") for `sec-hpo study launch studies/search/drive_sec.yaml`.
# SEC-DDPG on the drive (PMSM current control) over the full hyperparameter table, at the
# grid study's scale. The paper tuned on the grid only and reused the configuration on the
# drive; this is the study it did not run. Cluster work: run it on PostgreSQL, e.g.
#   sec-hpo study launch studies/search/drive_sec.yaml --storage postgresql://user@db/sec --workers 32
# The objective is the drive's HPO set (20 seeded episodes of random references, docs/benchmarks.md, drive:
# training distribution), not the 20-reference test episode, so the test stays a test.
benchmark: drive
method: sec-ddpg
algo: ddpg
budget_steps: 500000
evaluations: 5
trials: 12000
workers: 16
seed: 0
search: all
sampler: {name: tpe, startup_trials: 100}
pruner: {name: median, startup_trials: 50, warmup_evaluations: 2}
objective:
  test_case: hpo
  options: {episodes: 20, episode_steps: 1000}
  seeds_per_trial: 1
  on_diverged: prune
lease: {heartbeat_s: 60, grace_s: 600, max_retries: 3}
