"""Friction models: paper Eq. 16-17, dissipation, smoothing, LuGre steady state."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq

from jaxftc import friction

V = jnp.linspace(-0.5, 0.5, 2001)


def params(smoothing=0.0):
    return friction.FrictionParams(0.25, 0.4, 0.6, 0.02, smoothing, 1e4, 100.0)


def test_stribeck_matches_paper_equation_16():
    v = np.asarray(V)
    ref = (0.25 + 0.15 * np.exp(-((v / 0.02) ** 2))) * np.sign(v) + 0.6 * v
    np.testing.assert_allclose(friction.stribeck(V, params()), ref, atol=1e-15)


def test_coulomb_viscous_matches_paper_equation_17():
    v = np.asarray(V)
    np.testing.assert_allclose(
        friction.coulomb_viscous(V, params()), 0.25 * np.sign(v) + 0.6 * v, atol=1e-15
    )


@pytest.mark.parametrize("model", ["stribeck", "coulomb_viscous"])
@pytest.mark.parametrize("smoothing", [0.0, 1e-3])
def test_static_friction_dissipates(model, smoothing):
    force = friction.friction_force(model, V, jnp.zeros_like(V), params(smoothing))
    assert np.all(np.asarray(force * V) >= 0.0)


def test_models_agree_at_high_speed():
    """Paper Fig. 3: the Coulomb+viscous model matches Stribeck when |v| >> vs."""
    v = jnp.array([0.2, -0.3, 0.5])
    np.testing.assert_allclose(
        friction.stribeck(v, params()), friction.coulomb_viscous(v, params()), rtol=1e-12
    )


def test_smoothing_tends_to_the_exact_model_away_from_zero():
    v = jnp.array([-0.1, -0.02, 0.03, 0.2])
    np.testing.assert_allclose(
        friction.stribeck(v, params(1e-4)), friction.stribeck(v, params()), rtol=1e-12
    )
    g = jax.grad(lambda v: friction.stribeck(v, params(1e-3)))(0.0)
    assert np.isfinite(g) and g > 0


def test_lugre_steady_state_is_the_stribeck_curve():
    p = params()
    for v in [0.005, 0.02, -0.05, 0.3]:
        # steady state: the root of dz/dt (scipy), then the force there
        z = brentq(
            lambda z, v=v: float(friction.friction_state_rate("lugre", v, z, p)), -1e-3, 1e-3
        )
        np.testing.assert_allclose(
            friction.friction_force("lugre", v, z, p), friction.stribeck(v, p), rtol=1e-6
        )


def test_lugre_presliding_is_a_spring():
    """At rest after a tiny displacement dx, the bristles give F = sigma0 dx (pre-sliding)."""
    p = params()
    dx, n = 1e-6, 1000
    z = 0.0
    for _ in range(n):  # creep forward at v = dx/(n h)
        z = z + (dx / n) * friction.friction_state_rate("lugre", 1e-3, z, p) / 1e-3
    force_at_rest = friction.friction_force("lugre", 0.0, z, p)
    np.testing.assert_allclose(force_at_rest, p.lugre_stiffness * dx, rtol=2e-2)


@pytest.mark.parametrize("model", ["stribeck", "coulomb_viscous", "lugre"])
@pytest.mark.parametrize("smoothing", [0.0, 1e-3])
def test_static_smooth_choice_is_the_traced_one(model, smoothing):
    """``smooth=`` fixed at trace time gives what the traced choice on ``p.smoothing`` gives,
    values and velocity gradients, for both settings."""
    p = params(smoothing)
    z = jnp.full_like(V, 1e-5)
    smooth = smoothing > 0
    for fn in (friction.friction_force, friction.friction_state_rate):
        np.testing.assert_array_equal(fn(model, V, z, p, smooth), fn(model, V, z, p))

        def grad(s, fn=fn):
            return jax.vmap(jax.grad(lambda v: fn(model, v, 1e-5, p, s)))(V)

        np.testing.assert_array_equal(grad(smooth), grad(None))
    if smooth:  # and the static choice is really the tanh (not the sign)
        np.testing.assert_allclose(
            friction.smooth_sign(V, p.smoothing, True), np.tanh(np.asarray(V) / 1e-3), rtol=1e-12
        )


def test_unknown_model_is_refused():
    with pytest.raises(ValueError, match="not one of"):
        friction.friction_force("dahl", V, V, params())
