"""What the tool asks of a benchmark: one `Benchmark` object per benchmark package (envs/grid,
envs/drive), listed in envs.registry.

Building the object must stay cheap (no simulator import): `sec-hpo --help` lists the benchmarks
and their test cases. The heavy modules (plant env, test cases, baseline) are imported on use.
"""
from __future__ import annotations

import importlib
import inspect
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Mapping

from envs.errors import InputError

if TYPE_CHECKING:
    import gymnasium as gym

    from envs.testcases import TestCase


@dataclass(frozen=True)
class Signal:
    """A tracked output: its trace column `name` (e.g. "v_d"), its reference's column and unit."""

    name: str
    reference: str
    unit: str


def resolve(target: str | Any) -> Any:
    """The object named by "module:attribute", imported now; an object is returned as it is."""
    if not isinstance(target, str):
        return target
    module, _, attribute = target.partition(":")
    return getattr(importlib.import_module(module), attribute)


class Benchmark:
    """A control benchmark: plant env, test cases, baseline controller, tracked signals.

    Subclasses set the class attributes and implement `make_plant_env` and `make_baseline`.
    `test_cases` are the standard ones (runnable without options), `option_test_cases` need
    options (e.g. a user file); both map a name to its factory, "module:function" (imported on
    first use) or the function itself, called as `factory(**options) -> TestCase`.
    """

    name: str
    description: str
    tracked_signals: tuple[Signal, ...]
    test_cases: Mapping[str, str | Callable[..., TestCase]]
    option_test_cases: Mapping[str, str | Callable[..., TestCase]] = {}
    baseline_gains: type | None = None      # dataclass of the baseline's tunable gains
    # "module:Class" of the plant env batched over K envs of one configuration (the batched and
    # population engines and batched scoring step it); None: the benchmark is stepped one env at a time
    vector_env: str | None = None

    def make_plant_env(self, *, episode_steps: int, reward_gamma: float = 0.0, training: bool = True,
                       **plant_kwargs) -> gym.Env:
        """The bare plant env; `training` = the training distribution (random starts/references)."""
        raise NotImplementedError

    def make_baseline(self, gains: Any = None) -> Callable:
        """The baseline controller with `gains` (a `baseline_gains` instance; None = the paper's)."""
        raise NotImplementedError

    def make_vector_env(self, envs: list) -> Any:
        """`envs` (plant envs of one configuration, from make_plant_env or a test case) as one
        batch: the `vector_env` class over them; InputError if the benchmark has none."""
        if self.vector_env is None:
            raise InputError(f"benchmark {self.name!r} has no batched plant env: it steps one env at a time")
        return resolve(self.vector_env)(envs)

    def baseline(self) -> Callable:
        """The baseline controller with the paper's gains."""
        return self.make_baseline(None)

    def test_case_names(self) -> tuple[str, ...]:
        return tuple(self.test_cases)

    def _factory(self, name: str) -> Callable[..., TestCase]:
        table = {**self.test_cases, **self.option_test_cases}
        if name not in table:
            raise InputError(f"unknown {self.name} test case {name!r}; choose one of {', '.join(table)}")
        return resolve(table[name])

    def test_case_options(self, name: str) -> tuple[str, ...]:
        """The option names test case `name` takes."""
        return tuple(inspect.signature(self._factory(name)).parameters)

    def test_case(self, name: str, **options: Any) -> TestCase:
        """The test case `name`, built with `options` (InputError for an unknown name or option)."""
        factory = self._factory(name)
        try:
            inspect.signature(factory).bind(**options)
        except TypeError as exc:
            allowed = ", ".join(inspect.signature(factory).parameters) or "none"
            raise InputError(f"{self.name} test case {name!r}: {exc} (options: {allowed})") from None
        try:
            return factory(**options)
        except InputError as exc:
            raise InputError(f"{self.name} test case {name!r}: {exc}") from None
