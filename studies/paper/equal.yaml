# `sec-hpo paper --scale equal`: the paper's question with equal tuning. Per benchmark one SEC-DDPG
# and one DDPG study over the same search space with the same budget (studies/search/equal_*.yaml),
# then each study's three best trials (by tuning score) re-validated on 8 fresh test seeds, every
# test case, and the report comparing each method's best trial. A few hours per benchmark on 2
# cores. Format: hpo/pipelines/scales.py.
description: equal-budget tuning of SEC-DDPG and DDPG (48 trials each), the best three re-validated on 8 fresh seeds
workers: 2
benchmarks:
  grid:
    tune:
      studies: [search/equal_grid_sec.yaml, search/equal_grid_ddpg.yaml]
      top: 3
    seeds: 100-107
    test_cases: [steady-state, load-steps, validation, hpo]
  drive:
    tune:
      studies: [search/equal_drive_sec.yaml, search/equal_drive_ddpg.yaml]
      top: 3
    seeds: 100-107
    test_cases: [steady-state, references, reference-changes, hpo]
