# Run file: one agent's configuration (format: hpo/agents/schema.py) for `sec-hpo train --config studies/runs/authors_grid_ddpg.yaml` and seed sweeps.
# What the authors' code effectively ran for plain DDPG on the grid (docs/hyperparameters.md): N = 5e5
# instead of 5e6 and the learning-rate decay ended at start + 0.324. Everything else is the
# paper's best.
benchmark: grid
method: ddpg
algo: ddpg
steps: 500000
config:
  lr_decay_end: 0.599
