"""Seed statistics of a sweep (one metric value per seed): robust aggregates, bootstrap CIs and the
SEC-vs-DDPG comparisons the paper lacked.

All metrics are rewards (<= 0, higher is better; docs/evaluation.md). Bootstrap intervals are the
percentile intervals of scipy.stats.bootstrap, as rliable reports them; resampling is seeded.
Functions return None where a value does not exist (too few seeds); the tables say why.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import pandas as pd
from scipy import stats

from envs.errors import InputError

N_RESAMPLES = 2000


def interquartile_mean(values) -> float:
    """IQM: the mean of the middle 50 % (scipy.stats.trim_mean with 25 % cut at each end)."""
    return float(stats.trim_mean(np.asarray(values, dtype=float), 0.25))


def _bootstrap(samples: Sequence[np.ndarray], statistic, *, paired: bool = False, confidence: float = 0.95,
               seed: int = 0) -> tuple[float, float] | None:
    if any(len(s) < 2 for s in samples):
        return None
    ci = stats.bootstrap(tuple(samples), statistic, paired=paired, vectorized=True, axis=-1,
                         n_resamples=N_RESAMPLES, confidence_level=confidence, method="percentile",
                         rng=np.random.default_rng(seed)).confidence_interval
    return float(ci.low), float(ci.high)


def _pooled_iqm(*strata, axis=-1):
    return stats.trim_mean(np.concatenate(strata, axis=axis), 0.25, axis=axis)


def interquartile_mean_ci(strata: Sequence, confidence: float = 0.95, seed: int = 0) -> tuple[float, float] | None:
    """Stratified bootstrap CI of the IQM of all values pooled: each stratum (e.g. one test case's
    seeds) is resampled on its own, so every resample keeps each stratum's size. None with a
    stratum of fewer than 2 values."""
    return _bootstrap([np.asarray(s, dtype=float) for s in strata], _pooled_iqm, confidence=confidence, seed=seed)


def improvement_percent(sec: float, ddpg: float) -> float:
    """How much smaller SEC's error is than DDPG's, in percent of DDPG's: 100 (1 - sec/ddpg) for
    rewards <= 0. (The paper's "more than 50 %" and "38 %" are 100 sec/ddpg, the remaining share:
    -0.0273/-0.0528 = 52 %, -0.0473/-0.1236 = 38 %; the reductions are 48 % and 62 %.)"""
    if ddpg >= 0:
        raise InputError(f"DDPG metric = {ddpg}: the improvement in percent needs a negative reward")
    return 100.0 * (1.0 - sec / ddpg)


def _iqm_improvement(sec, ddpg, axis=-1):
    return 100.0 * (1.0 - stats.trim_mean(sec, 0.25, axis=axis) / stats.trim_mean(ddpg, 0.25, axis=axis))


def improvement_ci(sec_values, ddpg_values, confidence: float = 0.95,
                   seed: int = 0) -> tuple[float, tuple[float, float] | None]:
    """The improvement in percent of SEC's IQM over DDPG's IQM, and its bootstrap CI (the two
    methods' seeds resampled independently)."""
    sec, ddpg = np.asarray(sec_values, dtype=float), np.asarray(ddpg_values, dtype=float)
    point = improvement_percent(interquartile_mean(sec), interquartile_mean(ddpg))
    return point, _bootstrap([sec, ddpg], _iqm_improvement, confidence=confidence, seed=seed)


def _beats(sec, ddpg, axis=-1):
    return np.mean((sec > ddpg) + 0.5 * (sec == ddpg), axis=axis)


def probability_sec_beats_ddpg(sec: pd.Series, ddpg: pd.Series, confidence: float = 0.95,
                               seed: int = 0) -> tuple[float, int, tuple[float, float] | None] | None:
    """P(SEC > DDPG) over the seeds both have a value for (indexed by seed; ties count 1/2), the
    number of pairs and the paired bootstrap CI; None without a common seed."""
    pairs = pd.concat({"sec": sec, "ddpg": ddpg}, axis=1).dropna()
    if pairs.empty:
        return None
    a, b = pairs["sec"].to_numpy(), pairs["ddpg"].to_numpy()
    return float(_beats(a, b)), len(pairs), _bootstrap([a, b], _beats, paired=True, confidence=confidence, seed=seed)


def mann_whitney_p(sec_values, ddpg_values) -> float | None:
    """Two-sided Mann-Whitney U p-value (the seeds of the two methods as independent samples)."""
    if len(sec_values) < 1 or len(ddpg_values) < 1:
        return None
    return float(stats.mannwhitneyu(sec_values, ddpg_values, alternative="two-sided").pvalue)


def failure_rate(values, pi: float, factor: float) -> float:
    """Share of seeds whose error is more than `factor` times the PI's: metric < factor * pi."""
    if pi >= 0:
        raise InputError(f"PI metric = {pi}: a failure threshold needs a negative reward")
    if factor < 1:
        raise InputError(f"failure factor = {factor}: choose a factor >= 1 (times the PI's error)")
    return float(np.mean(np.asarray(values, dtype=float) < factor * pi))
