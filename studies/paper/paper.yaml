# `sec-hpo paper --scale paper`: the paper's budget, for a cluster (a PostgreSQL --storage and many
# --workers): its configuration (docs/hyperparameters.md) at the 5e5 steps the authors' code ran, 550 seeds
# per method as in the paper (~2.8 h per agent on one core with the 4 x 295 critic, docs/evaluation.md, cost).
# Format: hpo/pipelines/paper.py.
description: the paper's configuration, 5e5 steps, 550 seeds per method
workers: 16
benchmarks:
  grid:
    config: paper
    methods: [sec-ddpg, ddpg]
    seeds: 1000-1549
    steps: 500000
    test_cases: [steady-state, load-steps, validation]
  drive:
    config: paper
    methods: [sec-ddpg, ddpg]
    seeds: 1000-1549
    steps: 500000
    test_cases: [steady-state, references, reference-changes]
