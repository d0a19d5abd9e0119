# `sec-hpo paper --scale demo`: the paper's pipeline at a tiny budget (minutes on 2 cores): PI
# baselines, a sweep of SEC-DDPG and DDPG from one configuration, the report. Format: hpo/pipelines/paper.py.
# Tiny networks and budgets: the numbers show the machinery, not the method.
description: tiny networks, 1500 steps, 3 seeds per method
workers: 2
benchmarks:
  grid:
    config: runs/tiny_grid_sec.yaml        # a run file (relative to studies/) or `paper`
    methods: [sec-ddpg, ddpg]
    seeds: 100-102
    steps: 1500
    test_cases: [steady-state, load-steps]
  drive:
    config: runs/tiny_drive_sec.yaml
    methods: [sec-ddpg, ddpg]
    seeds: 100-102
    steps: 1500
    test_cases: [steady-state, reference-changes]
