"""A test case's episodes run as one batch over the batched plant (hpo.agents.evaluation's metrics)."""
from __future__ import annotations

import numpy as np
import torch
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from torch import nn

from envs import vector
from envs.errors import InputError
from envs.registry import get_benchmark
from envs.testcases import TestCase, TestResult
from hpo.agents import build, schema
from hpo.agents.rundir import RunRecord
from hpo.agents.schema import BATCHED_BENCHMARKS


def batchable(spec: schema.RunSpec, test_case: TestCase) -> bool:
    """Whether evaluate_batched runs `test_case` for an agent of `spec`, and gains by it: several
    episodes, a deterministic policy (DDPG/TD3), a benchmark with a batched plant env whose
    envs the test case builds (the drive's on the vector plant, not on GEM)."""
    if len(test_case.episode_seeds) < 2 or spec.algo not in schema.BATCHED_ALGOS:
        return False
    benchmark = get_benchmark(test_case.benchmark)
    if test_case.benchmark not in BATCHED_BENCHMARKS or benchmark.vector_env is None:
        return False
    try:
        benchmark.make_vector_env([test_case.make_env()])
    except InputError:       # envs the vector env does not batch
        return False
    return True


def evaluate_batched(model: OffPolicyAlgorithm, record_or_spec: RunRecord | schema.RunSpec,
                     test_case: TestCase) -> TestResult:
    """hpo.agents.evaluation.evaluate_model with the test case's episodes run as one batch (DDPG/TD3).

    The episodes' plant envs come from the test case itself (make_env, one per episode seed) and
    are stepped by the benchmark's vector env under the agent's batched stack (SEC without penalties, the
    trained xi); the metrics are those TestCase.run computes. The episodes of a test case have
    one length (the vector envs' lockstep).
    """
    spec = record_or_spec.spec if isinstance(record_or_spec, RunRecord) else record_or_spec
    if test_case.benchmark not in BATCHED_BENCHMARKS:
        raise InputError(f"batched evaluation runs benchmark {', '.join(BATCHED_BENCHMARKS)} only, "
                         f"got {test_case.benchmark!r}")
    seeds = [int(seed) for seed in test_case.episode_seeds]
    plants = get_benchmark(test_case.benchmark).make_vector_env([test_case.make_env() for _ in seeds])
    venv = vector.wrap_for_agent(plants, past_measurements=spec.config["past_measurements"],
                                 sec=build.sec_config(spec.config, spec.method, total_steps=0))
    obs, _ = venv.reset(seed=seeds)
    rewards, noise_free, errors = [], [], []
    done = False
    while not done:
        obs, _, terminated, truncated, info = venv.step(policy_actions(model.policy, obs))
        done = bool(terminated[0] or truncated[0])
        rewards.append(info["reward_task"])
        noise_free.append(info["reward_noise_free"])
        errors.append(info["tracking_error"])
    # (steps, episodes) -> the episodes one after another, as TestCase.run lays them out
    steps = len(rewards)
    errors = np.stack(errors, axis=1)       # (episodes, steps, axes)
    return test_case.result(np.array(rewards).T.ravel(), np.array(noise_free).T.ravel(),
                            errors.reshape(len(seeds) * steps, -1), [steps] * len(seeds),
                            measurement_noise=bool(plants.has_measurement_noise))


def policy_actions(policy: nn.Module, obs: np.ndarray) -> np.ndarray:
    """AgentController's deterministic action for each row of obs (E, obs_dim), bit for bit.

    The linear layers run row by row: for a batch torch picks another matmul kernel, whose
    float32 rounding the closed loop would carry into the metrics (~1e-9 over the HPO set).
    Activations are elementwise and run on the whole batch.
    """
    x = torch.as_tensor(obs, dtype=torch.float32)
    with torch.no_grad():
        for layer in policy.actor.mu:
            # each row copied to a fresh (aligned) tensor: MKL picks its kernel by alignment too
            x = torch.cat([layer(row.clone()) for row in x.split(1)]) if isinstance(layer, nn.Linear) else layer(x)
    return policy.unscale_action(x.cpu().numpy())
