"""Scenario distribution: parsing, validation, and draws checked against scipy.stats."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import jaxftc
from jaxftc import distribution as dist_mod
from jaxftc.distribution import Distribution, ParameterDistribution, sample
from jaxftc.scenario import load

N = 4000


@pytest.fixture(scope="module")
def loop():
    return jaxftc.build(jaxftc.Scenario(), jnp.float64)


def _draws(dist, loop, n=N, seed=0):
    keys = jax.random.split(jax.random.key(seed), n)
    new, draws = jax.jit(jax.vmap(lambda k: sample(dist, loop, k)))(keys)
    return new, jax.tree.map(np.asarray, draws)


CART_POLE_SAMPLED = (
    "plant.cart_mass",
    "plant.pole_mass",
    "plant.pole_length",
    "friction.coulomb",
    "friction.static",
    "friction.viscous",
    "noise_std",
    "disturbance_std",
    "initial.pole_angle",
)


def test_defaults_are_issue_3(loop):
    new, d = _draws(Distribution(), loop)
    p, nom = new.params, loop.params.nominal
    for name, lo, hi in [
        ("plant.cart_mass", 0.9, 1.1),
        ("plant.pole_mass", 0.9, 1.1),
        ("plant.pole_length", 0.95, 1.05),
        ("friction.coulomb", 0.7, 2.0),
        ("friction.static", 0.7, 2.0),
        ("friction.viscous", 0.7, 2.0),
        ("noise_std", 0.5, 2.0),
        ("disturbance_std", 0.5, 2.0),
        ("initial.pole_angle", -0.05, 0.05),
    ]:
        ks = stats.kstest(d[name], stats.uniform(lo, hi - lo).cdf)
        assert ks.pvalue > 1e-3, (name, ks)
    np.testing.assert_allclose(p.plant.cart_mass, d["plant.cart_mass"] * float(nom.cart_mass))
    np.testing.assert_allclose(p.plant.pole_mass, d["plant.pole_mass"] * float(nom.pole_mass))
    np.testing.assert_allclose(p.plant.pole_length, d["plant.pole_length"] * float(nom.pole_length))
    np.testing.assert_allclose(p.friction.coulomb, d["friction.coulomb"] * 0.25)
    np.testing.assert_allclose(p.friction.static, d["friction.static"] * 0.4)
    np.testing.assert_allclose(p.friction.viscous, d["friction.viscous"] * 0.6)
    np.testing.assert_allclose(p.initial_state[:, 2], d["initial.pole_angle"])
    np.testing.assert_allclose(p.disturbance_std, d["disturbance_std"] * 5e-3)
    np.testing.assert_allclose(
        p.noise_std, d["noise_std"][:, None] * np.asarray(loop.params.noise_std)[None, :]
    )
    # Independent draws per parameter.
    assert abs(np.corrcoef(d["friction.coulomb"], d["friction.viscous"])[0, 1]) < 0.06
    assert "friction.stribeck_velocity" not in d
    assert Distribution().sampled == tuple(
        n for n in dist_mod.parameters() if n in CART_POLE_SAMPLED
    )


def test_only_the_plant_is_perturbed(loop):
    new, _ = _draws(Distribution(), loop, n=64)
    p, q = new.params, loop.params
    # Nominal model, gain, filter and the stale model-based compensator keep built values.
    for got, ref in [
        (p.nominal, q.nominal),
        (p.gain, q.gain),
        (p.filter, q.filter),
        (p.model_compensator, q.model_compensator),
        (p.compensator, q.compensator),
        (p.plant.gravity, q.plant.gravity),
        (p.initial_state[:, [0, 1, 3]], q.initial_state[np.array([0, 1, 3])]),
    ]:
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(ref), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.broadcast_to(np.asarray(b), a.shape))
    assert float(q.model_compensator.coulomb) == 0.25 and float(q.model_compensator.viscous) == 0.6


@pytest.mark.parametrize(
    "spec, reference",
    [
        ({"family": "normal", "mean": 0.01, "std": 0.02}, stats.norm(0.01, 0.02)),
        (
            {"family": "truncated", "mean": 0.0, "std": 0.03, "low": -0.02, "high": 0.05},
            stats.truncnorm(-0.02 / 0.03, 0.05 / 0.03, loc=0.0, scale=0.03),
        ),
    ],
)
def test_real_families_against_scipy(loop, spec, reference):
    dist = Distribution.from_table({"initial.pole_angle": spec})
    _, d = _draws(dist, loop)
    assert stats.kstest(d["initial.pole_angle"], reference.cdf).pvalue > 1e-3


def test_lognormal_and_absolute(loop):
    dist = Distribution.from_table(
        {
            "friction.coulomb": {"family": "lognormal", "median": 1.5, "sigma": 0.4},
            "plant.cart_mass": {"family": "uniform", "low": 2.0, "high": 3.0, "relative": False},
            "plant.pole_mass": 1.2,
        }
    )
    new, d = _draws(dist, loop)
    assert stats.kstest(d["friction.coulomb"], stats.lognorm(0.4, scale=1.5).cdf).pvalue > 1e-3
    np.testing.assert_allclose(new.params.friction.coulomb, 0.25 * d["friction.coulomb"])
    np.testing.assert_array_equal(new.params.plant.cart_mass, d["plant.cart_mass"])
    assert d["plant.cart_mass"].min() >= 2.0 and d["plant.cart_mass"].max() <= 3.0
    np.testing.assert_allclose(new.params.plant.pole_mass, 1.2 * 0.1)


def test_friction_scale_is_common_and_model_stays_stale(loop):
    dist = Distribution.from_table(
        {
            "friction_scale": {"family": "uniform", "low": 0.7, "high": 2.0},
            "friction.coulomb": 1.0,
            "friction.static": 1.0,
            "friction.viscous": 1.0,
        }
    )
    new, d = _draws(dist, loop, n=256)
    s = d["friction_scale"]
    fr = new.params.friction
    np.testing.assert_allclose(fr.coulomb, 0.25 * s)
    np.testing.assert_allclose(fr.static, 0.4 * s)
    np.testing.assert_allclose(fr.viscous, 0.6 * s)
    np.testing.assert_allclose(dist_mod.friction_scale(dist, d), s)
    np.testing.assert_array_equal(new.params.model_compensator.coulomb, 0.25)


def test_scenario_family_keeps_the_built_value(loop):
    dist = Distribution.from_table({n: {"family": "scenario"} for n in dist_mod.parameters()})
    new, d = sample(dist, loop, jax.random.key(3))
    assert d == {}
    for a, b in zip(jax.tree.leaves(new), jax.tree.leaves(loop), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_draws_are_keyed_per_parameter(loop):
    key = jax.random.key(7)
    a = sample(Distribution(), loop, key)[1]
    other = Distribution.from_table({"plant.pole_mass": 1.0, "friction.coulomb": 0.9})
    b = sample(other, loop, key)[1]
    kept = ("plant.cart_mass", "friction.static", "friction.viscous", "noise_std")
    for name in (*kept, "initial.pole_angle"):
        assert float(a[name]) == float(b[name])
    # Jitted and eager agree; the spec is hashable (usable as a static argument).
    c = jax.jit(sample, static_argnums=0)(Distribution(), loop, key)[1]
    for name in a:
        np.testing.assert_allclose(c[name], a[name], rtol=1e-12)


def test_round_trip_and_load_with_overrides(tmp_path):
    cfg = tmp_path / "mc.toml"
    cfg.write_text(
        "[montecarlo]\nruns = 10\n[montecarlo.plant]\n"
        'cart_mass = { family = "uniform", low = 0.8, high = 1.2 }\n'
    )
    _, extras = load(
        cfg,
        [
            'montecarlo.friction.coulomb={family="lognormal", median=1.0, sigma=0.1}',
            "montecarlo.friction.static=2",
        ],
        extra_sections=("montecarlo",),
    )
    dist = Distribution.from_table(extras["montecarlo"], ignore=("runs",))
    assert dist["plant.cart_mass"] == ParameterDistribution("uniform", True, low=0.8, high=1.2)
    assert dist["friction.coulomb"].family == "lognormal" and dist["friction.static"].value == 2.0
    assert dist["friction.viscous"] == Distribution()["friction.viscous"]
    assert Distribution.from_table(dist.to_dict()) == dist
    assert hash(dist) == hash(Distribution.from_table(dist.to_dict()))


U, MC = "uniform", r"montecarlo\."
BAD = [
    (
        {"plant.cart_mass": {"family": U, "low": 1.2, "high": 0.8}},
        r"plant\.cart_mass\.low = 1\.2: must be <=",
    ),
    (
        {"initial.pole_angle": {"family": "normal", "mean": 0, "std": -1}},
        r"initial\.pole_angle\.std = -1\.0: must be >=",
    ),
    (
        {"friction.coulomb": {"family": "gamma"}},
        r"friction\.coulomb\.family = 'gamma': must be one of fixed, uniform",
    ),
    ({"cart_mas": 1.0}, r"cart_mas: unknown parameter \(allowed for plant cart_pole: plant\.cart"),
    ({"friction.coulomb": {"low": 0.1}}, r"friction\.coulomb\.family = None"),
    (
        {"plant.cart_mass": {"family": "normal", "mean": 1, "std": 0.1}},
        r"plant\.cart_mass\.family = 'normal'",
    ),
    (
        {"plant.pole_mass": {"family": U, "low": -0.1, "high": 1}},
        r"plant\.pole_mass\.low = -0\.1: plant\.pole_mass",
    ),
    ({"noise_std": {"family": "fixed", "value": 1, "relative": False}}, r"noise_std\.relative"),
    ({"friction.coulomb": {"family": U, "low": 0.5}}, r"friction\.coulomb\.high: missing"),
    (
        {"friction.coulomb": {"family": U, "low": 0.5, "high": 1, "std": 1}},
        r"friction\.coulomb\.std: unknown key",
    ),
    (
        {"friction.coulomb": {"family": "lognormal", "median": 1, "sigma": -0.1}},
        r"friction\.coulomb\.sigma = -0\.1",
    ),
    (
        {"friction.coulomb": {"family": "fixed", "value": "big"}},
        r"friction\.coulomb\.value = 'big': must be a number \(finite\)",
    ),
    ({"friction.coulomb": "big"}, r"friction\.coulomb = 'big': must be a number or a table"),
]


@pytest.mark.parametrize("table, match", BAD)
def test_bad_input_names_the_field(table, match):
    with pytest.raises(jaxftc.ScenarioError, match=MC + match):
        Distribution.from_table(table)
