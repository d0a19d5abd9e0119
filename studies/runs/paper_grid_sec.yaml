# Run file: one agent's configuration (format: hpo/agents/schema.py) for `sec-hpo train --config studies/runs/paper_grid_sec.yaml` and seed sweeps.
# The paper's sec-ddpg configuration for the grid benchmark (docs/hyperparameters.md, the paper's values).
# Every hyperparameter keeps its schema default, which is the paper's best (hpo/agents/schema.py; the
# paper tuned on the grid and reused the values on the drive). N = 5e6 as in the paper.
benchmark: grid
method: sec-ddpg
algo: ddpg
steps: 5000000
config: {}
