"""A run's learning curve: one row per training episode, built the same way by the sb3 engine
(hpo.agents.callbacks.LearningCurve) and the batched one (hpo.agents.batched), so both write the
same columns with the same numbers."""
from __future__ import annotations

from typing import Any

from envs.wrappers import SecConfig, penalty_weights

CURVE_COLUMNS = ("episode", "step", "length", "partial", "reward", "reward_task", "reward_noise_free",
                 "penalty_p", "penalty_i", "kappa_p", "kappa_i", "actor_loss", "critic_loss", "learning_rate",
                 "wall_s")
EVAL_COLUMNS = ("step", "mean_reward", "mean_reward_noise_free", "rms_error", "wall_s")
# per-step values an episode's row averages
SUMMED = ("reward", "reward_task", "reward_noise_free", "penalty_p", "penalty_i")


def curve_row(*, episode: int, step: int, length: int, partial: bool, sums: dict[str, float],
              sec: SecConfig | None, losses: dict[str, float], learning_rate: float, wall_s: float) -> dict[str, Any]:
    """One row of CURVE_COLUMNS: the per-step means of `sums` over the episode's `length` steps,
    the SEC penalty weights kappa_P(k), kappa_I(k) at the row's global step k (0 without SEC),
    the last update's `losses` (actor_loss, critic_loss; NaN before the first), the learning rate
    and the wall time [s]."""
    kappa_p, kappa_i = penalty_weights(sec, step)
    return {"episode": episode, "step": step, "length": length, "partial": partial,
            **{key: value / length for key, value in sums.items()}, "kappa_p": kappa_p, "kappa_i": kappa_i,
            **losses, "learning_rate": learning_rate, "wall_s": round(wall_s, 3)}
