# Study definition: one Optuna HPO study (format: hpo/studies/definition.py's docstring) for
# `sec-hpo study launch studies/search/grid_pi_noise_free.yaml --enqueue-paper`.
# The grid's cascade PI (docs/benchmarks.md, grid baseline) re-tuned on the NOISE-FREE objective: grid_pi.yaml tunes on
# the measured reward, most of which is measurement noise (docs/evaluation.md), and its gains lost to
# the authors' on the noise-free metric. Same search space; the HPO test case (100 episodes x 1000
# steps of the random load process, random initial state), re-seeded from the first seed of the
# tuning pool (so the standard HPO, validation and steady-state seeds stay out of tuning).
benchmark: grid
method: pi
trials: 60
workers: 2
seed: 0
search:
  voltage_kp: {low: 0.0, high: 0.5}              # A/V; linear so that 0 (the authors') is reachable
  voltage_ki: {low: 1.0, high: 2000.0, log: true}  # A/(V s)
  current_kp: {low: 1.0e-3, high: 0.3, log: true}  # 1/A (modulation per ampere)
  current_ki: {low: 0.1, high: 1000.0, log: true}  # 1/(A s)
sampler: {name: tpe, startup_trials: 10}
objective:
  test_case: hpo
  options: {episodes: 100, episode_steps: 1000}
  metric: mean_reward_noise_free
