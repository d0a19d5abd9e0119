# `sec-hpo paper --scale small`: the paper's comparison sized for a 2-core machine, about an hour per
# benchmark with 2 workers: the paper's configuration with a 2 x 64 critic (studies/runs/small_*),
# N = 5e4 (~3 min per agent at ~250-300 env steps/s), 8 test seeds per method. Format: hpo/pipelines/paper.py.
description: paper configuration with a 2 x 64 critic, 5e4 steps, 8 seeds per method
workers: 2
benchmarks:
  grid:
    config: runs/small_grid_sec.yaml
    methods: [sec-ddpg, ddpg]
    seeds: 100-107
    steps: 50000
    test_cases: [steady-state, load-steps, validation]
  drive:
    config: runs/small_drive_sec.yaml
    methods: [sec-ddpg, ddpg]
    seeds: 100-107
    steps: 50000
    test_cases: [steady-state, references, reference-changes]
