"""Adaptive filter: convergence to a constant fault at docs/model.md's rates, covariance bound."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxftc import adaptive_filter as af

T = 1e-3
TOTAL_MASS = 1.1  # M + m
FAULT = -0.3  # f = -F_fric
U = 0.5
BETA, LAM = 12.0, 8.8


def stream(duration, y0=0.0):
    """Noise-free (y, M1, M2) of the cart-pole's decoupled output with a constant fault.

    With ``y0 = 0`` the regression identity ``y - lam yf - M2f = M1f f`` holds from t = 0;
    otherwise a transient ``exp(-lam t) y0`` is added to it."""
    t = np.arange(int(round(duration / T))) * T
    m1 = np.full_like(t, 1.0 / TOTAL_MASS)
    m2 = np.full_like(t, U / TOTAL_MASS)
    y = y0 + (m1 * FAULT + m2) * t  # dy/dt = M1 f + M2, exactly
    return t, jnp.asarray(y), jnp.asarray(m1), jnp.asarray(m2)


def params(p_max=np.inf):
    return af.FilterParams(BETA, LAM, 1.0, p_max)


def states_over(p, y, m1, m2):
    coeffs = af.discretize(p, T)

    def step(s, inp):
        s = af.update(s, *inp, coeffs)
        return s, s

    return jax.lax.scan(step, af.init(p), (y, m1, m2))[1]


def test_low_pass_filters_are_exact_for_held_inputs():
    t, y, m1, m2 = stream(1.0, y0=0.05)
    s = states_over(params(), y, m1, m2)
    # after the update at sample k the filtered signals are those at t_k
    np.testing.assert_allclose(
        s.m1_filtered, (1 / TOTAL_MASS) * (1 - np.exp(-LAM * t)) / LAM, rtol=1e-12, atol=1e-15
    )
    # the output filter is exact for a ramp (first-order hold): yf = int_0^t e^{-lam(t-s)} y(s)ds
    y0, slope = float(y[0]), float(y[1] - y[0]) / T
    yf_exact = y0 * (1 - np.exp(-LAM * t)) / LAM + slope * (
        t / LAM - (1 - np.exp(-LAM * t)) / LAM**2
    )
    np.testing.assert_allclose(s.output_filtered, yf_exact, rtol=1e-10, atol=1e-15)


def test_converges_to_a_constant_fault_at_rate_beta():
    t, y, m1, m2 = stream(6.0)
    s = states_over(params(), y, m1, m2)
    m1f_inf = (1 / TOTAL_MASS) / LAM
    np.testing.assert_allclose(s.m1_filtered[-1], m1f_inf, rtol=1e-10)
    # P: logistic from P0 to P* = beta N^2 / M1f^2 (about 1.14e3 with the defaults)
    p_star = BETA * (1 + m1f_inf**2) / m1f_inf**2
    assert p_star == pytest.approx(1.14e3, rel=5e-3)
    np.testing.assert_allclose(s.covariance[-1], p_star, rtol=1e-6)
    # estimate -> fault; the discretisation is exact for this signal, so there is no bias
    fhat = np.asarray(s.fault_estimate)
    assert abs(fhat[-1] - FAULT) < 1e-9
    # once P has settled, d fhat/dt ~ beta (f - fhat): the error decays like exp(-beta t)
    window = (t > 1.0) & (t < 2.0)
    slope = np.polyfit(t[window], np.log(np.abs(fhat[window] - fhat[-1])), 1)[0]
    assert slope == pytest.approx(-BETA, rel=0.03)


def test_covariance_bound_holds_and_estimate_still_converges():
    t, y, m1, m2 = stream(12.0)
    s = states_over(params(p_max=200.0), y, m1, m2)
    assert float(jnp.max(s.covariance)) <= 200.0
    assert abs(float(s.fault_estimate[-1]) - FAULT) < 1e-3 * abs(FAULT)


def test_run_on_a_stream_equals_stepping_by_hand():
    _, y, m1, m2 = stream(0.5)
    est, final = af.run(params(), y, m1, m2, T)
    s = states_over(params(), y, m1, m2)
    np.testing.assert_array_equal(est[1:], -s.fault_estimate[:-1])
    assert float(est[0]) == 0.0
    np.testing.assert_array_equal(final.fault_estimate, s.fault_estimate[-1])


def test_update_is_stable_for_large_gains():
    """The per-sample exact integration cannot blow up, unlike forward Euler at beta T > 2."""
    _, y, m1, m2 = stream(2.0)
    est, _ = af.run(af.FilterParams(5000.0, 500.0, 1.0, np.inf), y, m1, m2, T)
    assert np.all(np.isfinite(np.asarray(est)))
    assert abs(float(est[-1]) + FAULT) < 1e-6
