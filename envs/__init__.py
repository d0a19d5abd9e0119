"""Benchmarks and wrappers: one package per benchmark (envs/grid, envs/drive) listed in
envs.registry, the plant contract (envs.plant), the SEC and feature wrappers, the agent env stack,
generic test cases and metrics. Nothing here knows about RL training."""
