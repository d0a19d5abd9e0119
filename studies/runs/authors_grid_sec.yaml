# Run file: one agent's configuration (format: hpo/agents/schema.py) for `sec-hpo train --config studies/runs/authors_grid_sec.yaml` and seed sweeps.
# What the authors' code effectively ran for SEC-DDPG on the grid (docs/sec.md and docs/hyperparameters.md):
# N = 5e5 instead of 5e6, the learning-rate decay ended at start + 0.324, and T_AW was
# multiplied by their unrounded T_I (0.311 * 0.661). Everything else is the paper's best.
benchmark: grid
method: sec-ddpg
algo: ddpg
steps: 500000
config:
  lr_decay_end: 0.599
  integrator_gain: 0.311
  anti_windup_gain: 0.2056
