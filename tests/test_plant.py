"""Plant: energy balance, conservation, RK4 order (against invariants and closed forms)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxftc.plants import cart_pole as plant
from jaxftc.rollout import rk4_step

P = plant.CartPoleParams(1.1, 0.11, 0.3, 9.81)


def _random_states(n, seed=0):
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.uniform(-1, 1, (n, 4)) * np.array([1.0, 2.0, 1.5, 4.0]))


def test_equations_of_motion_match_the_lagrangian_form():
    """Paper Eq. 1 (docs/model.md): the accelerations of Eq. 2 satisfy both balance equations."""
    rng = np.random.default_rng(1)
    M, m, L, g = P
    for x in _random_states(20):
        u, f, d = rng.normal(size=3)
        xd = plant.vector_field(x, u, f, d, P)
        xdd, thdd = xd[1], xd[3]
        s, c = jnp.sin(x[2]), jnp.cos(x[2])
        eq1 = (M + m) * xdd + m * L * thdd * c - m * L * x[3] ** 2 * s - (u - f)
        eq2 = m * xdd * c + m * L * thdd - m * g * s - d / L
        np.testing.assert_allclose([eq1, eq2], 0.0, atol=1e-12)


def test_energy_rate_is_the_power_of_the_external_forces():
    """dE/dt = (u - F) x2 + d x4 along the vector field, on random states."""
    rng = np.random.default_rng(2)
    for x in _random_states(20):
        u, f, d = rng.normal(size=3)
        rate = jnp.dot(jax.grad(plant.energy)(x, P), plant.vector_field(x, u, f, d, P))
        np.testing.assert_allclose(rate, (u - f) * x[1] + d * x[3], atol=1e-12)


def test_frictionless_energy_is_conserved_with_rk4():
    x = jnp.array([0.0, 0.3, 0.8, -1.0])  # large swing, far from linear
    rhs = jax.jit(lambda w: plant.vector_field(w, 0.0, 0.0, 0.0, P))
    e0 = plant.energy(x, P)

    def body(w, _):
        w = rk4_step(rhs, w, 1e-3)
        return w, plant.energy(w, P)

    _, energies = jax.lax.scan(body, x, None, length=5000)
    drift = np.max(np.abs(np.asarray(energies) - float(e0)))
    assert drift < 1e-9 * abs(float(e0)) + 1e-12, drift


def test_rk4_converges_with_order_four():
    x0 = jnp.array([0.0, 0.5, np.pi - 0.6, 0.0])  # swinging below the pivot: smooth, bounded
    T = 2.0
    rhs = lambda w: plant.vector_field(w, 0.2, 0.0, 0.0, P)  # noqa: E731

    def solve(n):
        h = T / n
        return jax.lax.fori_loop(0, n, lambda _, w: rk4_step(rhs, w, h), x0)

    ref = solve(8192)
    ns = np.array([160, 320, 640, 1280])  # asymptotic regime
    errs = np.array([float(jnp.max(jnp.abs(solve(int(n)) - ref))) for n in ns])
    order = np.polyfit(np.log(T / ns), np.log(errs), 1)[0]  # slope of log err vs log h
    assert order == pytest.approx(4.0, abs=0.25), (order, errs)


def test_disturbance_cannot_change_horizontal_momentum():
    """L_{p_d} xbar = 0 and the torque's only effect on xbar: (M+m) dxbar/dt = u - F."""
    M, m, _, _ = P
    for x in _random_states(10, seed=3):
        grad = jax.grad(plant.horizontal_momentum_velocity)(x, P)
        np.testing.assert_allclose(jnp.dot(grad, plant.disturbance_field(x, P)), 0, atol=1e-12)
        xd = plant.vector_field(x, 0.7, 0.2, 3.0, P)
        np.testing.assert_allclose((M + m) * jnp.dot(grad, xd), 0.7 - 0.2, atol=1e-12)


@pytest.mark.parametrize("dtype, atol", [(np.float64, 8e-15), (np.float32, 2.5e-7)])
def test_polynomial_sin_cos_matches_numpy(dtype, atol):
    """The rollout's one-reduction sin/cos against libm, far beyond the angles it meets."""
    x = np.concatenate([np.linspace(-7.0, 7.0, 20001), np.linspace(-1e3, 1e3, 20001)])
    x = x.astype(dtype)
    # Jitted, as the rollout runs it (op by op it compiles each of its operations in turn).
    s, c = jax.jit(plant.sin_cos)(jnp.asarray(x))
    assert s.dtype == dtype
    ref = x.astype(np.float64)
    np.testing.assert_allclose(np.asarray(s, np.float64), np.sin(ref), rtol=0, atol=atol)
    np.testing.assert_allclose(np.asarray(c, np.float64), np.cos(ref), rtol=0, atol=atol)
    ds = jax.jit(jax.vmap(jax.grad(lambda v: plant.sin_cos(v)[0])))(jnp.asarray(x[:50]))
    np.testing.assert_allclose(np.asarray(ds, np.float64), np.cos(ref[:50]), rtol=0, atol=atol)
