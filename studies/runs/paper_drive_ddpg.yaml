# Run file: one agent's configuration (format: hpo/agents/schema.py) for `sec-hpo train --config studies/runs/paper_drive_ddpg.yaml` and seed sweeps.
# The paper's ddpg configuration for the drive benchmark (docs/hyperparameters.md, the paper's values).
# Every hyperparameter keeps its schema default, which is the paper's best (hpo/agents/schema.py; the
# paper tuned on the grid and reused the values on the drive). N = 5e6 as in the paper.
benchmark: drive
method: ddpg
algo: ddpg
steps: 5000000
config: {}
