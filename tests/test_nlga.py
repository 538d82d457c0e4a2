"""NLGA design: decoupling, detectability, M1/M2 against paper Eq. 14 and docs/model.md."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxftc import nlga, plants
from jaxftc.plants import CartPole
from jaxftc.plants import cart_pole as plant

P = plant.CartPoleParams(1.0, 0.1, 0.3, 9.81)


def states(n=50, seed=0):
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.uniform(-1, 1, (n, 4)) * np.array([1.0, 2.0, 1.4, 5.0]))


@pytest.fixture(scope="module", params=["closed_form", "autodiff"])
def design(request):
    """The plant's design both ways: with the cart-pole's closed-form ``output_rates`` (what
    the rollout uses) and with ``M1``, ``M2`` derived by autodiff (any plant without one)."""
    d = nlga.plant_design(CartPole(), P)
    assert d.closed_form is not None
    return d if request.param == "closed_form" else d.autodiff()


OWN = [
    name
    for name in plants.names()
    if type(plants.get(name)).__module__.startswith("jaxftc.plants.")
    and plants.get(name).output_rates is not None
]


def test_the_cart_pole_has_a_closed_form():
    assert "cart_pole" in OWN


@pytest.mark.parametrize("name", OWN)
def test_every_own_plants_closed_form_passes_the_designs_check(name):
    """plant_design skips the check for jaxftc's own plants: it is run here instead."""
    plant = plants.get(name)
    params = plant.params({q.name: q.default for q in plant.parameters}, jnp.float64)
    nlga.design(
        nlga.system(plant),
        plant.decoupled_output,
        params,
        jnp.asarray(plant.sample_states()),
        rtol=64 * float(jnp.finfo(jnp.float64).eps),
        closed_form=plant.output_rates,
    )


def test_closed_form_rates_equal_the_autodiff_lie_derivatives():
    d = nlga.plant_design(CartPole(), P)
    xs = states(200, seed=4)
    u = jnp.asarray(np.random.default_rng(4).normal(scale=20.0, size=len(xs)))

    def both(design):
        m1 = jax.vmap(design.m1, (0, None))(xs, P)
        return m1, jax.vmap(design.m2, (0, 0, None))(xs, u, P)

    (m1, m2), (m1_ad, m2_ad) = (
        jax.jit(both, static_argnums=0)(d),
        jax.jit(both, static_argnums=0)(d.autodiff()),
    )
    np.testing.assert_allclose(m1, m1_ad, rtol=1e-13)
    np.testing.assert_allclose(m2, m2_ad, rtol=1e-13, atol=1e-12)
    assert float(jnp.std(m2)) > 1.0  # u varies: M2 is checked away from 0


def test_a_wrong_closed_form_is_refused():
    """A plant whose ``output_rates`` misses a term is refused at the design, naming it."""

    class Wrong(CartPole):
        def output_rates(self, x, u, p):
            return jnp.full_like(u, 1.0 / (p.cart_mass + p.pole_mass)), u / p.cart_mass

    assert Wrong.__module__ == __name__  # not one of jaxftc's own: checked at every design
    with pytest.raises(nlga.DesignError, match=r"output_rates: closed-form M2 = .* u = 1"):
        nlga.plant_design(Wrong(), P)

    class WrongM1(CartPole):
        def output_rates(self, x, u, p):
            return jnp.full_like(u, 1.0 / p.cart_mass), u / (p.cart_mass + p.pole_mass)

    with pytest.raises(nlga.DesignError, match=r"closed-form M1"):
        nlga.plant_design(WrongM1(), P)


def test_output_is_decoupled_from_the_pivot_torque(design):
    for x in states():
        assert abs(float(design.disturbance_gain(x, P))) < 1e-13


def test_m1_matches_paper_eq14_and_its_simplification(design):
    M, m = P.cart_mass, P.pole_mass
    for x in states(seed=1):
        c, s = np.cos(float(x[2])), np.sin(float(x[2]))
        eq14 = (1 - m * c**2 / (M + m)) / (M + m * s**2)
        np.testing.assert_allclose(design.m1(x, P), eq14, rtol=1e-13)
        np.testing.assert_allclose(design.m1(x, P), 1 / (M + m), rtol=1e-13)


def test_m2_simplifies_to_u_over_total_mass(design):
    """Gravity and centripetal terms of L_n xbar cancel exactly (docs/model.md)."""
    M, m = P.cart_mass, P.pole_mass
    rng = np.random.default_rng(2)
    for x in states(seed=2):
        u = rng.normal()
        np.testing.assert_allclose(design.m2(x, u, P), u / (M + m), atol=1e-12)


def test_output_derivative_identity(design):
    """dxbar/dt = M1 f + M2 along the full dynamics, any d (the filter's model, Eq. 10)."""
    rng = np.random.default_rng(3)
    for x in states(seed=3):
        u, F, d = rng.normal(size=3)
        from jax import grad

        rate = jnp.dot(
            grad(plant.horizontal_momentum_velocity)(x, P), plant.vector_field(x, u, F, d, P)
        )
        np.testing.assert_allclose(rate, design.m1(x, P) * (-F) + design.m2(x, u, P), atol=1e-12)


def test_coupled_output_is_refused():
    with pytest.raises(nlga.DesignError, match="not decoupled"):
        nlga.design(nlga.system(CartPole()), lambda x, p: x[3], P, states(8))


def test_undetectable_output_is_refused():
    """The cart position is decoupled (L_pd x1 = 0) but blind to the fault (L_l x1 = 0)."""
    with pytest.raises(nlga.DesignError, match="not detectable"):
        nlga.design(nlga.system(CartPole()), lambda x, p: x[0], P, states(8))


def test_generic_design_on_another_system():
    """A double integrator with a disturbance on a second channel: xbar = x2 works."""
    sys = nlga.InputAffineSystem(
        drift=lambda x, p: jnp.stack([x[1], 0.0 * x[0], -p * x[2]]),
        input_field=lambda x, p: jnp.array([0.0, 1.0, 0.0]),
        fault_field=lambda x, p: jnp.array([0.0, 1.0, 0.0]),
        disturbance_field=lambda x, p: jnp.array([0.0, 0.0, 1.0]),
    )
    d = nlga.design(sys, lambda x, p: x[1], 2.0, jnp.ones((3, 3)))
    np.testing.assert_allclose(d.m1(jnp.ones(3), 2.0), 1.0)
    np.testing.assert_allclose(d.m2(jnp.ones(3), 0.5, 2.0), 0.5)


def test_a_plants_checks_compile_once_and_run_at_every_design():
    """plant_design keeps a plant's compiled checks (a repeated build no longer recompiles
    them) and runs them on each call's parameters: tests/test_plants.py's pushed axis is
    refused twice, the second time through the kept program."""
    plant = CartPole()
    nlga.plant_design(plant, P)
    hits = nlga._plant_conditions.cache_info().hits
    heavier = P._replace(cart_mass=2.0)
    d = nlga.plant_design(plant, heavier)
    assert nlga._plant_conditions.cache_info().hits == hits + 1
    np.testing.assert_allclose(d.m1(jnp.zeros(4), heavier), 1 / 2.1, rtol=1e-15)
