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


def batch_plants(spec: schema.RunSpec, test_case: TestCase):
    """The test case's episode envs as one batched plant env (one env per episode seed), or None
    where evaluate_batched would not run it or would not gain: one episode, a stochastic policy
    (SAC), a benchmark without a batched plant env, or envs that it does not batch (the drive on
    GEM's plant)."""
    if len(test_case.episode_seeds) < 2 or spec.algo not in schema.BATCHED_ALGOS:
        return None
    benchmark = get_benchmark(test_case.benchmark)
    if benchmark.vector_env is None:
        return None
    try:
        return benchmark.make_vector_env([test_case.make_env() for _ in test_case.episode_seeds])
    except InputError:
        return None


def batchable(spec: schema.RunSpec, test_case: TestCase) -> bool:
    """Whether evaluate_model runs `test_case` for an agent of `spec` as one batch (batch_plants)."""
    return batch_plants(spec, test_case) is not None


def evaluate_batched(model: OffPolicyAlgorithm, record_or_spec: RunRecord | schema.RunSpec,
                     test_case: TestCase, plants=None) -> TestResult:
    """hpo.agents.evaluation.evaluate_model with the test case's episodes run as one batch (DDPG/TD3).

    The episodes' plant envs come from the test case itself (make_env, one per episode seed;
    `plants`: those already batched by batch_plants) and are stepped by the benchmark's vector
    env under the agent's batched stack (SEC without penalties, the trained xi); the metrics are
    those TestCase.run computes. The episodes of a test case have one length (the vector envs'
    lockstep).
    """
    spec = record_or_spec.spec if isinstance(record_or_spec, RunRecord) else record_or_spec
    seeds = [int(seed) for seed in test_case.episode_seeds]
    if plants is None:
        if get_benchmark(test_case.benchmark).vector_env is None:
            raise InputError(f"batched evaluation runs benchmark {', '.join(BATCHED_BENCHMARKS)} only, "
                             f"got {test_case.benchmark!r}")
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
