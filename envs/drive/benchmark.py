"""The drive benchmark as the registry sees it (envs.registry); importing it does not import
gym-electric-motor (the env, test cases and PI are imported on use)."""
from __future__ import annotations

from envs.benchmark import Benchmark, Signal
from envs.errors import InputError


class DriveBenchmark(Benchmark):
    name = "drive"
    description = "PMSM at constant speed, dq current control (exact plant; gym-electric-motor on request)"
    tracked_signals = (Signal("i_d", "i_ref_d", "A"), Signal("i_q", "i_ref_q", "A"))
    test_cases = {
        "steady-state": "envs.drive.cases:steady_state",
        "references": "envs.drive.cases:references_test",
        "reference-changes": "envs.drive.cases:reference_changes",
        "hpo": "envs.drive.cases:hpo_objective",
    }
    vector_env = "envs.drive.vector:VectorDriveEnv"   # the vector plant's envs only (not plant="gem")

    def make_plant_env(self, *, episode_steps: int, reward_gamma: float = 0.0, training: bool = True,
                       **plant_kwargs):
        """`DriveEnv`; `plant_kwargs` are its own, e.g. plant="gem" (default: the vector plant)."""
        from envs.drive.env import DriveEnv
        return DriveEnv(episode_steps=episode_steps, reward_gamma=reward_gamma, random_references=training,
                        **plant_kwargs)

    def make_baseline(self, gains: None = None):
        if gains is not None:
            raise InputError("the drive baseline (symmetrical-optimum PI) has no tunable gains")
        from envs.drive.pi import DrivePI
        return DrivePI()


BENCHMARK = DriveBenchmark()
