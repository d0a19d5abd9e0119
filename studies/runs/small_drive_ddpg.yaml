# Run file: one agent's configuration (format: hpo/agents/schema.py) for `sec-hpo train --config studies/runs/small_drive_ddpg.yaml` and seed sweeps.
# Small-budget ddpg on the drive, sized for a 2-core machine: a 2 x 64 critic instead of
# 4 x 295 (~250-300 env steps/s instead of ~50, docs/evaluation.md, cost) and N = 5e4 (~3 min per agent).
# The step-valued parameters are fractions of N, so the schedules keep the paper's shape.
# Everything else is the paper's best. bench/sec_vs_ddpg.py trains both small_grid_* files.
benchmark: drive
method: ddpg
algo: ddpg
steps: 50000
config:
  critic_layers: 2
  critic_neurons: 64
