# Study definition: one Optuna HPO study (format: README, "Study definition files") for `sec-hpo study launch studies/search/grid_sec.yaml`.
# The paper's search at its scale (section "DDPG Parameterization": more than 12 000 sampled
# configurations, each validated on 100 000 steps of the random load process): SEC-DDPG on the
# grid over the full hyperparameter table (hpo/agents/schema.py). Cluster work (docs/evaluation.md, cost: about
# 2.8 h per trial on one core at the paper's best network sizes): run it on PostgreSQL, e.g.
#   sec-hpo study launch studies/search/grid_sec.yaml --storage postgresql://user@db/sec --workers 32
# on each node, or on SQLite on one multi-core machine.
benchmark: grid
method: sec-ddpg
algo: ddpg
budget_steps: 500000        # what the authors' code ran (the paper states 5e6)
evaluations: 5              # 4 intermediate values for the pruner and curves, then the final score
trials: 12000
workers: 16
seed: 0
search: all
sampler: {name: tpe, startup_trials: 100}
pruner: {name: median, startup_trials: 50, warmup_evaluations: 2}
objective:
  test_case: hpo            # docs/evaluation.md: 100 seeded episodes x 1000 steps, random initial state
  options: {episodes: 100, episode_steps: 1000}
  seeds_per_trial: 1
  on_diverged: prune
lease: {heartbeat_s: 60, grace_s: 600, max_retries: 3}
