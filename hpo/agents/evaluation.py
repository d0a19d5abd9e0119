"""Trained agents on the benchmarks' test cases (envs.registry), deterministic policy.

`AgentController` adapts an SB3 model to the test-case controller interface: it wraps the test
case's plant env in the agent's own stack (SEC with the trained T_I, T_AW and no penalties, then
the features with the trained xi) and maps observations to the policy's deterministic action.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from envs.agent_env import wrap_for_agent
from envs.registry import get_test_case
from envs.testcases import TestCase, TestResult
from hpo.agents import build
from hpo.agents.batched import evaluation as batched_evaluation
from hpo.agents.rundir import RunDirectory, RunRecord, read_run_record
from hpo.agents.schema import RunSpec


class AgentController:
    """obs -> deterministic action of `model`; `wrap_env` builds the agent's env stack."""

    def __init__(self, model: OffPolicyAlgorithm, spec: RunSpec):
        self.policy = model.policy
        self.spec = spec

    def wrap_env(self, env: gym.Env) -> gym.Env:
        # total_steps = 0: the SEC penalties are a training device and are off in evaluation
        return wrap_for_agent(env, past_measurements=self.spec.config["past_measurements"],
                              sec=build.sec_config(self.spec.config, self.spec.method, total_steps=0))

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        # what model.predict(obs, deterministic=True) computes, without its per-call checks (3x faster)
        with torch.no_grad():
            action = self.policy(torch.as_tensor(obs, dtype=torch.float32)[None], deterministic=True)
        return self.policy.unscale_action(action.cpu().numpy()[0])


@dataclass
class Agent:
    """A trained agent loaded from its run directory."""

    model: OffPolicyAlgorithm
    record: RunRecord
    run_dir: Path

    @property
    def benchmark(self) -> str:
        return self.record.benchmark

    def controller(self) -> AgentController:
        return AgentController(self.model, self.record.spec)


def load_agent(run_dir: str | Path, device: str = "cpu") -> Agent:
    """The agent of a finished run; InputError for an unfinished or damaged run directory."""
    run = RunDirectory(run_dir)
    record = read_run_record(run.path)
    run.check_finished()
    return Agent(build.load_model(run.model_path, record.spec, seed=record.seed, device=device), record, run.path)


def evaluate_model(model: OffPolicyAlgorithm, record_or_spec: RunRecord | RunSpec, test_case: TestCase | str,
                   trace: bool = False) -> TestResult:
    """Score `model`, trained as `record_or_spec` says, on a test case (a TestCase or its name for
    the run's benchmark).

    A test case of several episodes (e.g. the HPO objective) runs them as one batch where the
    benchmark has a batched plant env and the policy is deterministic (DDPG/TD3): the same floats
    as one episode after another (hpo.agents.batched.evaluation), 4-8x faster. With `trace`, a
    single episode, SAC or GEM's drive plant, the episodes run one after another."""
    spec = record_or_spec.spec if isinstance(record_or_spec, RunRecord) else record_or_spec
    if isinstance(test_case, str):
        test_case = get_test_case(spec.benchmark, test_case)
    plants = None if trace else batched_evaluation.batch_plants(spec, test_case)
    if plants is not None:
        return batched_evaluation.evaluate_batched(model, spec, test_case, plants)
    return test_case.run(AgentController(model, spec), trace=trace)


def evaluate_models(models: list[OffPolicyAlgorithm], spec: RunSpec, test_case: TestCase) -> list[TestResult]:
    """evaluate_model of each model (all trained as `spec` says: e.g. the seeds of a batch), the
    models' episodes run as one batch where the benchmark has a batched plant env (the same floats
    as each model alone, hpo.agents.batched.evaluation), one model after another otherwise."""
    plants = batched_evaluation.batch_plants(spec, test_case, agents=len(models))
    if plants is None:
        return [evaluate_model(model, spec, test_case) for model in models]
    return batched_evaluation.evaluate_batched_models(models, spec, test_case, plants)


def evaluate_agent(run_dir: str | Path, test_case: TestCase | str, trace: bool = False) -> TestResult:
    agent = load_agent(run_dir)
    return evaluate_model(agent.model, agent.record, test_case, trace=trace)
