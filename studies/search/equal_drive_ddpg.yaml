# Study definition (format: README, "Study definition files"): equal-budget tuning on the drive, the
# ddpg half. Its twin equal_drive_sec.yaml tunes SEC-DDPG with the same search space
# (DDPG's is SEC-DDPG's minus the SEC fields), sampler and seed, trials, training budget, seeds per
# trial and objective, so the two methods are compared at equal tuning effort (sec-hpo paper
# --scale equal tunes both, then re-validates each study's three best trials on fresh seeds).
# Sized for 2 cores: the networks are fixed at the paper's actor (2 x 25) and a 2 x 64 critic (the
# paper's 4 x 295 costs ~6x per update), 15 000 training steps per seed, 3 seeds per trial trained
# as one batch (the batched engine), scored on 10 seeded episodes with one random reference each,
# median over seeds.
benchmark: drive
method: ddpg
algo: ddpg
engine: batched
budget_steps: 15000
evaluations: 1
trials: 48
workers: 2
seed: 0
search: all
fixed: {actor_layers: 2, actor_neurons: 25, critic_layers: 2, critic_neurons: 64}
sampler: {name: tpe, startup_trials: 10}
pruner: {name: none}
objective:
  test_case: hpo
  options: {episodes: 10, episode_steps: 1000}
  seeds_per_trial: 3
  aggregate: median
  on_diverged: prune
lease: {heartbeat_s: 10, grace_s: 120, max_retries: 3}
