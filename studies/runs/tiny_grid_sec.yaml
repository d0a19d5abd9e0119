# Run file: one agent's configuration (format: hpo/agents/schema.py) for `sec-hpo train --config studies/runs/tiny_grid_sec.yaml` and seed sweeps.
# Tiny sec-ddpg on the grid for the demo pipeline (studies/paper/demo.yaml): 1 x 10 actor,
# 1 x 16 critic, short training episodes, N = 1500; a sweep's ddpg keeps the fields it has.
# It shows the machinery in minutes on 2 cores, not the method.
benchmark: grid
method: sec-ddpg
algo: ddpg
steps: 1500
config:
  actor_layers: 1
  actor_neurons: 10
  critic_layers: 1
  critic_neurons: 16
  batch_size: 16
  train_freq: 50
  episode_steps: 150
  learning_starts: 50
