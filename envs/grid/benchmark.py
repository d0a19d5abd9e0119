"""The grid benchmark as the registry sees it (envs.registry); light to import (no simulator)."""
from __future__ import annotations

from typing import TYPE_CHECKING

from envs.benchmark import Benchmark, Signal

if TYPE_CHECKING:
    from envs.grid.pi import GridCascadePI, GridPIGains


class GridBenchmark(Benchmark):
    name = "grid"
    description = "inverter + LC filter + stochastic resistive load, dq0 voltage control"
    tracked_signals = (Signal("v_d", "v_ref_d", "V"), Signal("v_q", "v_ref_q", "V"), Signal("v_0", "v_ref_0", "V"))
    test_cases = {
        "steady-state": "envs.grid.cases:steady_state",
        "load-steps": "envs.grid.cases:load_steps",
        "validation": "envs.grid.cases:validation",
        "hpo": "envs.grid.cases:hpo_objective",
    }
    option_test_cases = {"profile": "envs.grid.cases:user_profile"}
    vector_env = "envs.vector:VectorGridEnv"

    @property
    def baseline_gains(self) -> type[GridPIGains]:
        from envs.grid.pi import GridPIGains
        return GridPIGains

    def make_plant_env(self, *, episode_steps: int, reward_gamma: float = 0.0, training: bool = True,
                       **plant_kwargs):
        from envs.grid.env import GridEnv
        return GridEnv(episode_steps=episode_steps, reward_gamma=reward_gamma, random_initial_state=training,
                       **plant_kwargs)

    def make_baseline(self, gains: GridPIGains | None = None) -> GridCascadePI:
        from envs.grid.pi import GridCascadePI, GridPIGains
        return GridCascadePI(GridPIGains() if gains is None else gains)


BENCHMARK = GridBenchmark()
