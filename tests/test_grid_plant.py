"""Grid plant physics against independent references (scipy ODE solver, matrix exponential)."""
import cmath
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from envs.errors import InputError
from envs.grid.frames import abc_to_dq0, dq0_to_abc, park_matrices
from envs.grid.plant import GridParams, GridPlant, _zoh_coefficients, zoh_discretise

P = GridParams()


def ode(t, x, m, r):
    """docs/benchmarks.md, grid per phase, three phases, x = [i_abc, v_abc]."""
    i, v = x[:3], x[3:]
    v_n = r * (v + P.r_capacitor_ohm * i) / (r + P.r_capacitor_ohm)
    di = (m * P.v_dc / 2 - P.r_filter_ohm * i - v_n) / P.inductance_h
    dv = (i - v_n / r) / P.capacitance_f
    return np.concatenate([di, dv])


@pytest.mark.slow
def test_plant_matches_tight_ode_solution_over_10000_steps():
    rng = np.random.default_rng(7)
    steps = 10_000
    r_load = rng.uniform(14.0, 200.0, size=(steps, 3))     # changes every step, per phase
    m_abc = rng.uniform(-1.0, 1.0, size=(steps, 3))
    i0, v0 = rng.uniform(-P.i_nom, P.i_nom, 3), rng.uniform(-P.v_nom, P.v_nom, 3)
    plant = GridPlant(P)
    plant.reset(i0, v0)
    x = np.concatenate([i0, v0])
    err_i = err_v = 0.0
    for k in range(steps):
        i, v = plant.step(m_abc[k], r_load[k])
        x = solve_ivp(ode, (0.0, P.ts_s), x, args=(m_abc[k], r_load[k]), method="DOP853",
                      rtol=1e-12, atol=1e-10).y[:, -1]
        err_i, err_v = max(err_i, np.abs(i - x[:3]).max()), max(err_v, np.abs(v - x[3:]).max())
    assert err_v <= 1e-6 and err_i <= 1e-7, (err_v, err_i)


@pytest.mark.parametrize("r_load_ohm", [0.01, 0.05, 14.0, 57.3, 200.0, 1e4, 1e300])
def test_discretisation_equals_matrix_exponential(r_load_ohm):
    # 0.01 Ohm (the lowest allowed) and 0.05 Ohm are overdamped (real eigenvalues), the others oscillate
    L, C, rc = P.inductance_h, P.capacitance_f, P.r_capacitor_ohm
    r = r_load_ohm
    a = np.array([[-(P.r_filter_ohm + r * rc / (r + rc)) / L, -r / ((r + rc) * L)],
                  [r / ((r + rc) * C), -1.0 / ((r + rc) * C)]])
    augmented = np.zeros((3, 3))
    augmented[:2, :2], augmented[0, 2] = a, P.v_dc / (2 * L)
    reference = expm(augmented * P.ts_s)
    phi, gamma = zoh_discretise(r)
    np.testing.assert_allclose(phi, reference[:2, :2], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(gamma, reference[:2, 2], rtol=1e-9, atol=1e-12)
    scalar = _zoh_coefficients(float(r), P, cmath)
    vector = _zoh_coefficients(np.array([r]), P, np)
    np.testing.assert_allclose(np.array(scalar), np.array(vector)[:, 0], rtol=1e-9)


def test_batched_plant_equals_single_plants():
    rng = np.random.default_rng(3)
    n, steps = 8, 50
    r = rng.uniform(14, 200, size=(steps, n, 1))
    m = rng.uniform(-1, 1, size=(steps, n, 3))
    batch = GridPlant(P, (n,))
    batch.reset(v_abc=np.full((n, 3), 10.0))
    singles = [GridPlant(P) for _ in range(n)]
    for s in singles:
        s.reset(v_abc=np.full(3, 10.0))
    for k in range(steps):
        batch.step(m[k], r[k])
        for j, s in enumerate(singles):
            s.step(m[k, j], float(r[k, j, 0]))
    np.testing.assert_allclose(batch.v_abc, np.array([s.v_abc for s in singles]), rtol=1e-12)


def test_steady_state_gain_matches_dc_circuit():
    # DC modulation m on a resistive load: v = R / (R + R_f) * m v_DC / 2 once settled
    plant = GridPlant(P)
    plant.reset()
    for _ in range(5000):
        i, v = plant.step(np.array([0.5, -0.2, 0.1]), 50.0)
    expected = 50.0 / (50.0 + P.r_filter_ohm) * np.array([0.5, -0.2, 0.1]) * P.v_dc / 2
    np.testing.assert_allclose(v, expected, rtol=1e-6)


@pytest.mark.parametrize("bad", [0.0, -5.0, float("nan"), float("inf"), 1e-5, 0.0099])
def test_plant_rejects_bad_resistance(bad):
    plant = GridPlant(P)
    plant.reset()
    with pytest.raises(InputError, match="load resistance"):
        plant.step(np.zeros(3), bad)
    with pytest.raises(InputError, match="load resistance"):
        plant.step(np.zeros(3), np.array([10.0, bad, 10.0]))


def test_closed_form_overflows_just_below_the_lowest_allowed_resistance():
    """Why the bound is where it is: unchecked, cosh(q ts) overflows at 0.007 Ohm (cmath raises,
    numpy gives non-finite entries), while 0.01 Ohm is exact (test above)."""
    with pytest.raises(OverflowError):
        _zoh_coefficients(0.007, P, cmath)
    assert not np.isfinite(zoh_discretise(0.007)[0]).all()


def test_park_transform_of_balanced_sinusoid_is_constant():
    amplitude, phase = 169.7, 0.3
    for k in range(0, 400, 37):
        theta = 2 * math.pi * 60 * k * 1e-4
        x_abc = amplitude * np.cos(theta + phase + np.array([0, -2 * np.pi / 3, 2 * np.pi / 3])) + 5.0
        d, q, z = abc_to_dq0(x_abc, theta)
        assert d == pytest.approx(amplitude * math.cos(phase))
        assert q == pytest.approx(amplitude * math.sin(phase))
        assert z == pytest.approx(5.0)
        np.testing.assert_allclose(dq0_to_abc(abc_to_dq0(x_abc, theta), theta), x_abc)
    park, inverse = park_matrices(0.7)
    np.testing.assert_allclose(park @ inverse, np.eye(3), atol=1e-14)
