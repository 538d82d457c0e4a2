"""Adaptive filter: convergence to a constant fault at docs/model.md's rates, covariance bound;
the batch fast path ``run_batch`` against ``vmap(run)``."""

import math
from functools import partial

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


# -- run_batch: the batch fast path ------------------------------------------------------------


def batch_streams(n, batch, seed=0):
    """Time-major ``(n, batch)`` streams, different per stream: a varying ``M1`` and ``M2``, a
    noisy output, so every lane of the filter takes its own path."""
    rng = np.random.default_rng(seed)
    t = np.arange(n)[:, None] * T
    lane = np.arange(batch)[None, :]
    y = 0.05 * np.sin(3.0 * t + lane) + 1e-3 * rng.standard_normal((n, batch)) + 0.01 * lane
    m1 = (1.0 + 0.1 * np.sin(lane + 2.0 * t)) / TOTAL_MASS
    m2 = 0.3 * np.cos(5.0 * t + lane) + 0.05 * rng.standard_normal((n, batch))
    return jnp.asarray(y), jnp.asarray(m1), jnp.asarray(m2)


@jax.jit
def vmapped_run(p, y, m1, m2, state):
    return jax.vmap(
        lambda a, b, c, s: af.run(p, a, b, c, T, s), in_axes=(1, 1, 1, 0), out_axes=(1, 0)
    )(y, m1, m2, state)


run_batch = jax.jit(af.run_batch, static_argnums=4)


def assert_close_relative(actual, expected, rtol):
    """``max |actual - expected| <= rtol * (1 + max |expected|)``, leaf by leaf."""
    for a, e in zip(jax.tree.leaves(actual), jax.tree.leaves(expected), strict=True):
        a, e = np.asarray(a, np.float64), np.asarray(e, np.float64)
        assert a.shape == e.shape
        scale = 1.0 + (np.max(np.abs(e)) if e.size else 0.0)
        assert np.max(np.abs(a - e), initial=0.0) <= rtol * scale


@pytest.mark.parametrize(("batch", "n"), [(1, 1), (3, 2), (8, 7), (17, 513), (100, 64)])
def test_run_batch_equals_vmapped_run(batch, n):
    y, m1, m2 = batch_streams(n, batch)
    for gains in ((BETA, LAM, 1.0, np.inf), (BETA, LAM, 1.0, 50.0), (5000.0, 500.0, 1.0, np.inf)):
        p = af.FilterParams(*(jnp.asarray(g) for g in gains))
        init = jax.tree.map(lambda v: jnp.broadcast_to(v, (batch,)), af.init(p))
        expected = vmapped_run(p, y, m1, m2, init)
        actual = run_batch(p, y, m1, m2, T)
        assert actual[0].shape == (n, batch)
        assert_close_relative(actual, expected, 1e-13)


def test_run_batch_continues_from_a_state_with_per_stream_gains():
    """Per-stream gains of shape (batch,), and a start mid-stream (``started = 1``): the second
    half from the first half's final state equals one run over the whole stream."""
    n, batch = 400, 5
    y, m1, m2 = batch_streams(n, batch, seed=1)
    p = af.FilterParams(
        jnp.linspace(5.0, 50.0, batch), jnp.linspace(2.0, 20.0, batch), jnp.ones(batch), np.inf
    )
    per_stream = jax.jit(jax.vmap(lambda q, a, b, c: af.run(q, a, b, c, T), in_axes=(0, 1, 1, 1)))
    whole, whole_final = per_stream(af.FilterParams(*p[:3], jnp.full(batch, np.inf)), y, m1, m2)
    first, mid = run_batch(p, y[:150], m1[:150], m2[:150], T)
    second, final = run_batch(p, y[150:], m1[150:], m2[150:], T, mid)
    assert_close_relative(jnp.concatenate([first, second]), whole.T, 1e-13)
    assert_close_relative(final, whole_final, 1e-13)


def test_run_batch_grad_equals_grad_of_vmapped_run():
    y, m1, m2 = batch_streams(120, 5)
    gains = (jnp.asarray(12.0), jnp.asarray(8.8), jnp.asarray(1.0), jnp.asarray(50.0))

    def loss(run, gains, y):
        est, final = run(af.FilterParams(*gains), y, m1, m2)
        return jnp.sum(est**2) + jnp.sum(final.covariance)

    def plain(p, y, m1, m2):
        init = jax.tree.map(lambda v: jnp.broadcast_to(v, (y.shape[1],)), af.init(p))
        return vmapped_run(p, y, m1, m2, init)

    def fast(p, y, m1, m2):
        return af.run_batch(p, y, m1, m2, T)

    expected = jax.jit(jax.grad(partial(loss, plain), argnums=(0, 1)))(gains, y)
    actual = jax.jit(jax.grad(partial(loss, fast), argnums=(0, 1)))(gains, y)
    for a, e in zip(jax.tree.leaves(actual), jax.tree.leaves(expected), strict=True):
        assert np.all(np.isfinite(np.asarray(a)))
        np.testing.assert_allclose(a, e, rtol=1e-10, atol=1e-10 * float(np.max(np.abs(e))))


def test_run_batch_composes_with_vmap_and_shard_map():
    y, m1, m2 = batch_streams(64, 4)
    stacked = [jnp.stack([a, 2.0 * a]) for a in (y, m1, m2)]
    est = jax.jit(jax.vmap(lambda a, b, c: af.run_batch(params(), a, b, c, T)[0]))(*stacked)
    for k in range(2):
        assert_close_relative(est[k], run_batch(params(), *(a[k] for a in stacked), T)[0], 1e-14)
    # shard_map types its loop carry as varying over the mesh axis (check_vma is on by default)
    mesh = jax.sharding.Mesh(np.array(jax.devices()[:1]), ("batch",))
    spec = jax.sharding.PartitionSpec(None, "batch")
    sharded = jax.shard_map(
        lambda a, b, c: af.run_batch(params(), a, b, c, T)[0],
        mesh=mesh,
        in_specs=(spec,) * 3,
        out_specs=spec,
    )
    assert_close_relative(jax.jit(sharded)(y, m1, m2), run_batch(params(), y, m1, m2, T)[0], 1e-14)


def test_run_batch_float32_stays_float32_and_close_to_float64():
    y, m1, m2 = batch_streams(2000, 9)
    p32 = af.FilterParams(*(jnp.asarray(v, jnp.float32) for v in (BETA, LAM, 1.0, np.inf)))
    est32, final32 = run_batch(p32, *(a.astype(jnp.float32) for a in (y, m1, m2)), T)
    assert est32.dtype == jnp.float32 and final32.covariance.dtype == jnp.float32
    ref = vmapped_run(
        p32,
        *(a.astype(jnp.float32) for a in (y, m1, m2)),
        jax.tree.map(lambda v: jnp.broadcast_to(v, (9,)), af.init(p32)),
    )[0]
    assert_close_relative(est32, ref, 1e-5)


def test_run_batch_rejects_streams_of_different_shapes():
    y, m1, m2 = batch_streams(10, 3)
    with pytest.raises(ValueError, match=r"run_batch: output, m1 and m2 must share one shape"):
        af.run_batch(params(), y, m1[:, :2], m2, T)
    with pytest.raises(ValueError, match=r"\(n_samples, batch\)"):
        af.run_batch(params(), y[:, 0], m1[:, 0], m2[:, 0], T)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_fast_one_minus_exp_over_is_accurate(dtype):
    """Within a few ulp of ``(1 - exp(-z)) / z`` (exact: ``math.expm1`` in float64, the series
    below 1e-4) from 1e-12 to 1e3, across the switch points 1e-4 and 1/2."""
    z = np.concatenate([np.logspace(-12, 3, 4001), [1e-4, 0.5, np.nextafter(0.5, 0.0)]])
    z = z.astype(dtype).astype(np.float64)
    exact = np.array([-math.expm1(-v) / v if v >= 1e-4 else 1 - v / 2 + v * v / 6 for v in z])
    fast = np.asarray(jax.jit(af._one_minus_exp_over_fast)(jnp.asarray(z, dtype)), np.float64)
    ulp = np.finfo(dtype).eps
    assert np.max(np.abs(fast - exact) / exact) <= 4 * ulp
    # and at z = 0 it is 1, as the exact form's limit
    assert float(af._one_minus_exp_over_fast(jnp.zeros((), dtype))) == 1.0
