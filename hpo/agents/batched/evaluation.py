"""A test case's episodes run as one batch over the batched plant (hpo.agents.evaluation's metrics)."""
from __future__ import annotations

import numpy as np
import torch
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from torch import nn
from torch.nn import functional as F

from envs import vector
from envs.errors import InputError
from envs.registry import get_benchmark
from envs.testcases import TestCase, TestResult
from hpo.agents import build, schema
from hpo.agents.rundir import RunRecord
from hpo.agents.schema import BATCHED_BENCHMARKS


def batch_plants(spec: schema.RunSpec, test_case: TestCase, agents: int = 1):
    """The test case's episode envs of `agents` agents (one env per agent and episode seed, agent
    by agent) as one batched plant env, or None where evaluate_batched_models would not run it or
    would not gain: one env in all, a stochastic policy (SAC), a benchmark without a batched plant
    env, or envs that it does not batch (the drive on GEM's plant)."""
    if len(test_case.episode_seeds) * agents < 2 or spec.algo not in schema.BATCHED_ALGOS:
        return None
    benchmark = get_benchmark(test_case.benchmark)
    if benchmark.vector_env is None:
        return None
    try:
        return benchmark.make_vector_env([test_case.make_env() for _ in range(agents) for _ in test_case.episode_seeds])
    except InputError:
        return None


def batchable(spec: schema.RunSpec, test_case: TestCase) -> bool:
    """Whether evaluate_model runs `test_case` for an agent of `spec` as one batch (batch_plants)."""
    return batch_plants(spec, test_case) is not None


def evaluate_batched(model: OffPolicyAlgorithm, record_or_spec: RunRecord | schema.RunSpec,
                     test_case: TestCase, plants=None) -> TestResult:
    """hpo.agents.evaluation.evaluate_model with the test case's episodes run as one batch (DDPG/TD3)."""
    return evaluate_batched_models([model], record_or_spec, test_case, plants)[0]


def evaluate_batched_models(models: list[OffPolicyAlgorithm], record_or_spec: RunRecord | schema.RunSpec,
                            test_case: TestCase, plants=None) -> list[TestResult]:
    """Per model (all trained as one spec says: e.g. the seeds of a batch) evaluate_model's result,
    every model's episodes run as one batch (DDPG/TD3).

    The episodes' plant envs come from the test case itself (make_env, one per model and episode
    seed; `plants`: those already batched by batch_plants) and are stepped by the benchmark's
    vector env under the agents' batched stack (SEC without penalties, the trained xi); model k
    drives envs k*E to (k+1)*E - 1 of the E episodes, row by row (policies_actions), so each gets the
    floats it gets alone. The metrics are those TestCase.run computes. The episodes of a test case
    have one length (the vector envs' lockstep).
    """
    spec = record_or_spec.spec if isinstance(record_or_spec, RunRecord) else record_or_spec
    seeds = [int(seed) for seed in test_case.episode_seeds]
    episodes = len(seeds)
    if plants is None:
        if get_benchmark(test_case.benchmark).vector_env is None:
            raise InputError(f"batched evaluation runs benchmark {', '.join(BATCHED_BENCHMARKS)} only, "
                             f"got {test_case.benchmark!r}")
        plants = get_benchmark(test_case.benchmark).make_vector_env(
            [test_case.make_env() for _ in models for _ in seeds])
    venv = vector.wrap_for_agent(plants, past_measurements=spec.config["past_measurements"],
                                 sec=build.sec_config(spec.config, spec.method, total_steps=0))
    obs, _ = venv.reset(seed=seeds * len(models))
    rewards, noise_free, errors = [], [], []
    policies, done = [model.policy for model in models], False
    while not done:
        obs, _, terminated, truncated, info = venv.step(policies_actions(policies, obs))
        done = bool(terminated[0] or truncated[0])
        rewards.append(info["reward_task"])
        noise_free.append(info["reward_noise_free"])
        errors.append(info["tracking_error"])
    # (steps, envs) -> per model its episodes one after another, as TestCase.run lays them out
    steps = len(rewards)
    rewards, noise_free, errors = np.array(rewards), np.array(noise_free), np.stack(errors, axis=1)
    results = []
    for k in range(len(models)):
        envs = slice(k * episodes, (k + 1) * episodes)
        results.append(test_case.result(rewards[:, envs].T.ravel(), noise_free[:, envs].T.ravel(),
                                        errors[envs].reshape(episodes * steps, -1), [steps] * episodes,
                                        measurement_noise=bool(plants.has_measurement_noise)))
    return results


def policies_actions(policies: list[nn.Module], obs: np.ndarray) -> np.ndarray:
    """AgentController's deterministic action of policy k (all of one action space) for each of
    rows k*E to (k+1)*E - 1 of obs (K*E, obs_dim), bit for bit.

    The linear layers run row by row: for a batch torch picks another matmul kernel, whose
    float32 rounding the closed loop would carry into the metrics (~1e-9 over the HPO set).
    Activations are elementwise and run on a policy's rows at once.
    """
    rows = len(obs) // len(policies)
    x_all = torch.as_tensor(obs, dtype=torch.float32)
    actions = []
    with torch.no_grad():
        for k, policy in enumerate(policies):
            x = x_all[k * rows:(k + 1) * rows]
            for layer in policy.actor.mu:
                if isinstance(layer, nn.Linear):
                    # each row copied to a fresh (aligned) tensor: MKL picks its kernel by alignment too
                    x = F.linear(x.clone(), layer.weight, layer.bias) if rows == 1 else \
                        torch.cat([F.linear(row.clone(), layer.weight, layer.bias) for row in x.split(1)])
                else:
                    x = layer(x)
            actions.append(x)
    return policies[0].unscale_action(torch.cat(actions).cpu().numpy())    # elementwise: per row as alone
