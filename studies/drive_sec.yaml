# SEC-DDPG on the drive (PMSM current control) over the full hyperparameter table, at the
# grid study's scale. The paper tuned on the grid only and reused the configuration on the
# drive; this is the study it did not run. Cluster work: run it on PostgreSQL, e.g.
#   sec-hpo study launch studies/drive_sec.yaml --storage postgresql://user@db/sec --workers 32
# The drive has no separate HPO reference set yet, so the objective is the 20-reference test
# episode itself (tuning on the test set; register a drive "hpo" case with its own DESSCA seed
# in envs/drive_cases.py and point test_case at it before drawing conclusions).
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
  test_case: references
  seeds_per_trial: 1
  on_diverged: prune
lease: {heartbeat_s: 60, grace_s: 600, max_retries: 3}
