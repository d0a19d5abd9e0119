# Study definition: one Optuna HPO study (format: README, "Study definition files") for `sec-hpo study launch studies/search/grid_pi.yaml`.
# The grid's cascade PI (docs/benchmarks.md, grid baseline): tune its four gains on the HPO objective set
# (docs/evaluation.md: 100 seeded episodes x 1000 steps of the random load process, random initial state).
# No training, so a trial costs one objective evaluation (about 7 s on one core).
# The authors tuned these gains with safe Bayesian optimisation over 100 episodes and got
# voltage Kp = 0, Ki = 182 A/(V s); current Kp = 0.0308 1/A, Ki = 13.3584 1/(A s)
# (`--enqueue-paper` runs them as the first trial).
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
