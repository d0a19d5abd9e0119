"""Benchmark plants and wrappers: grid plant + env, load process, drive env (GEM), SEC wrapper,
features/rewards, PI baselines and test cases. Nothing here knows about RL training."""
