"""The shipped plants through the plant interface: default scenarios, the NLGA design against
the hand-derived closed forms, the LQR against scipy's Riccati solver, a design that must be
refused, and the sampled-data loop against an independent continuous-time loop
(``tests/reference_plants.py``: NumPy/SciPy only, nothing from jaxftc)."""

import dataclasses
import math
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference_plants as ref

import jaxftc
from jaxftc import lqr, nlga, plants
from jaxftc.plants import LinearAxis, TwoMass

SHIPPED = ("cart_pole", "two_mass", "linear_axis")


@pytest.mark.parametrize("name", SHIPPED)
def test_default_scenario_is_complete_and_round_trips(name):
    s = jaxftc.default_scenario(name)
    assert s.plant.kind == name and s.plant_model is plants.get(name)
    again = jaxftc.Scenario.from_dict(tomllib.loads(s.to_toml()))
    assert again == s
    loop = jaxftc.build(s)
    n = s.plant_model.n_states
    assert loop.params.gain.shape == (n,) and loop.params.initial_state.shape == (n,)
    assert len(s.noise.state_std) == n and len(s.simulation.state_limit) == n


def test_unknown_plant_and_wrong_keys_are_refused():
    with pytest.raises(jaxftc.ScenarioError, match=r"plant.kind = 'crane': must be one of"):
        jaxftc.Scenario.from_dict({"plant": {"kind": "crane"}})
    with pytest.raises(jaxftc.ScenarioError, match=r"unknown key 'plant.cart_mass'.*motor_inertia"):
        jaxftc.Scenario.from_dict({"plant": {"kind": "two_mass", "cart_mass": 1.0}})
    with pytest.raises(jaxftc.ScenarioError, match=r"noise.state_std = .*list of 2 numbers"):
        jaxftc.default_scenario("linear_axis").with_overrides({"noise.state_std": [0, 0, 0, 0]})
    with pytest.raises(jaxftc.ScenarioError, match=r"nominal.mass = -1.0: must be > 0"):
        jaxftc.default_scenario("linear_axis").with_overrides({"nominal.mass": -1})


def test_switching_plant_by_override_starts_from_its_defaults():
    s = jaxftc.Scenario().with_overrides({"plant.kind": "two_mass", "filter.bandwidth": 5.0})
    assert s == jaxftc.default_scenario("two_mass").with_overrides({"filter.bandwidth": 5.0})


def _states(plant, k=32, seed=1):
    return np.random.default_rng(seed).uniform(-1, 1, (k, plant.n_states)) * plant.state_scale()


def test_two_mass_design_equals_the_hand_derivation():
    plant = TwoMass()
    p = plant.params(ref.TWO_MASS_NOMINAL)
    design = nlga.plant_design(plant, p)
    jm, k, c = (
        ref.TWO_MASS_NOMINAL[n] for n in ("motor_inertia", "shaft_stiffness", "shaft_damping")
    )
    for x, u in zip(_states(plant), np.linspace(-0.3, 0.3, 32), strict=True):
        xj = jnp.asarray(x)
        np.testing.assert_allclose(design.m1(xj, p), 1 / jm, rtol=1e-14)
        m2 = (u - k * (x[0] - x[2]) - c * (x[1] - x[3])) / jm
        np.testing.assert_allclose(design.m2(xj, u, p), m2, rtol=1e-12, atol=1e-12)
        assert float(design.disturbance_gain(xj, p)) == 0.0


def test_linear_axis_design_equals_the_hand_derivation():
    plant = LinearAxis()
    p = plant.params(ref.LINEAR_AXIS_NOMINAL)
    design = nlga.plant_design(plant, p)
    mass = ref.LINEAR_AXIS_NOMINAL["mass"]
    for x, u in zip(_states(plant), np.linspace(-300, 300, 32), strict=True):
        np.testing.assert_allclose(design.m1(jnp.asarray(x), p), 1 / mass, rtol=1e-14)
        np.testing.assert_allclose(design.m2(jnp.asarray(x), u, p), u / mass, rtol=1e-14)


@dataclasses.dataclass(frozen=True)
class _PushedAxis(LinearAxis):
    """The axis with a disturbance force entering exactly like the input (docs/model.md)."""

    name = "pushed_axis"

    def disturbance_field(self, x, p):
        return self.input_field(x, p)


def test_a_disturbance_entering_like_the_input_is_refused():
    plant = _PushedAxis()
    with pytest.raises(nlga.DesignError, match=r"not decoupled.*state position = .*velocity = "):
        nlga.plant_design(plant, plant.params(ref.LINEAR_AXIS_NOMINAL))
    scenario = jaxftc.default_scenario(plant)  # registers it: the scenario itself is valid
    with pytest.raises(nlga.DesignError, match="not decoupled"):
        jaxftc.build(scenario)


def test_two_mass_linearisation_and_lqr_against_scipy():
    a, b = lqr.linearize(TwoMass(), TwoMass().params(ref.TWO_MASS_NOMINAL))
    a_ref, b_ref = ref.two_mass_linearisation()
    np.testing.assert_allclose(a, a_ref, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(b, b_ref, rtol=1e-13, atol=1e-13)
    loop = jaxftc.build(jaxftc.default_scenario("two_mass"))
    k_ref = ref.two_mass_lqr()[0]
    np.testing.assert_allclose(np.asarray(loop.params.gain), np.ravel(k_ref), rtol=1e-9)


@pytest.mark.slow
def test_linear_axis_uses_the_published_cascade_and_its_saturation():
    s = jaxftc.default_scenario("linear_axis")
    np.testing.assert_allclose(s.controller.gain, ref.linear_axis_gain(), rtol=1e-12)
    assert s.controller.max_input == pytest.approx(351.5)
    loop = jaxftc.build(s.with_overrides({"initial.state": [0.0, 0.0]}))
    traj, _ = jax.jit(jaxftc.rollout)(loop, jax.random.key(0))
    u = np.asarray(traj.control)
    assert np.max(np.abs(u)) == pytest.approx(351.5)  # a start from rest saturates


# The loops of docs/model.md's sanity checks, noise-free, with tanh(v/eps) friction: two_mass needs
# a wider eps (its motor-speed time constant J_m eps / Fs must be resolved by RK4).
# The last number bounds the relative error at T = 0.5 ms (first order: about 2x per halving;
# measured 5.5e-3 and 1.8e-2, the axis's 120 rad/s loop and its saturated start-up).
CONVERGENCE = {
    "two_mass": (ref.two_mass_loop, 1e-2, 1e-2),
    "linear_axis": (ref.linear_axis_loop, 1e-3, 3e-2),
}


def _noise_free(name, eps, **extra):
    """The default scenario without noise, started at rest as the reference loops are."""
    n = plants.get(name).n_states
    return jaxftc.default_scenario(name).with_overrides(
        {
            "noise.state_std": [0.0] * n,
            "disturbance.std": 0.0,
            "friction.smoothing": eps,
            "initial.state": [0.0] * n,
            **extra,
        }
    )


@pytest.mark.slow
@pytest.mark.parametrize("name", list(CONVERGENCE))
def test_sampled_loop_converges_to_the_continuous_time_loop(name):
    reference_loop, eps, tol = CONVERGENCE[name]
    t_end = 2.0
    sol = reference_loop("nlga", t_end=t_end, switch_on=0.0, epsilon=eps)
    assert sol.success
    errors = []
    for ts in (4e-3, 2e-3, 1e-3, 5e-4):
        s = _noise_free(
            name,
            eps,
            **{
                "simulation.duration": t_end,
                "simulation.sample_time": ts,
                "simulation.substeps": round(ts / 2.5e-4),
                "compensator.switch_on": 0.0,
                "metrics.window_start": 0.0,
            },
        )
        traj, _ = jax.jit(jaxftc.rollout)(jaxftc.build(s), jax.random.key(0))
        sig = ref.loop_signals(sol, np.asarray(traj.time))
        sig["state"] = np.asarray(sig["state"]).T
        scale = np.max(np.abs(sig["state"]), axis=0)
        err_x = np.max(np.abs(np.asarray(traj.state) - sig["state"]) / scale)
        f_scale = np.max(np.abs(sig["friction_true"]))
        err_f = np.max(np.abs(np.asarray(traj.friction_estimate) - sig["friction_nlga"])) / f_scale
        errors.append(max(err_x, err_f))
    errors = np.array(errors)
    ratios = errors[:-1] / errors[1:]
    assert np.all(ratios > 1.6), (errors, ratios)  # first order in the sample time
    assert errors[-1] < tol, errors


@pytest.mark.slow
@pytest.mark.parametrize("name", list(CONVERGENCE))
def test_forty_second_sanity_loop_matches_the_reference(name):
    """docs/model.md's sanity check (eps = 1e-3, compensation from 20 s of 40 s) for every
    compensator: jaxftc's 1 ms sampled loop against the continuous-time reference."""
    reference_loop = CONVERGENCE[name][0]
    h = 5e-5 if name == "two_mass" else 1e-3  # two_mass: RK4 must resolve J_m eps / Fs
    s = _noise_free(name, 1e-3, **{"simulation.substeps": round(1e-3 / h)})
    loop = jaxftc.build(s)
    kinds = jaxftc.compensators.KINDS
    sel = jaxftc.compensators.selectors(kinds, loop.params.sample_time.dtype)
    run = jax.jit(jax.vmap(lambda c: jaxftc.rollout_metrics(loop.replace(compensator=c), key)))
    key = jax.random.key(0)
    m = run(sel)
    for j, kind in enumerate(kinds):
        expected = ref.window_metrics(reference_loop(kind, epsilon=1e-3))["tracking_rmse"]
        got = float(m.tracking_rmse[j])
        assert got == pytest.approx(expected, rel=0.08), (kind, got, expected)
    tr = dict(zip(kinds, np.asarray(m.tracking_rmse), strict=True))
    assert tr["none"] > tr["nlga"] and tr["none"] > tr["model"] and tr["oracle"] < tr["nlga"]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["two_mass", "linear_axis"])
def test_nlga_compensation_lowers_tracking_error_with_noise(name):
    """The default scenario as `jaxftc simulate` runs it (noise, 40 s, switch-on at 20 s)."""
    s = jaxftc.default_scenario(name)
    loop = jaxftc.build(s)
    sel = jaxftc.compensators.selectors(("none", "nlga"), loop.params.sample_time.dtype)
    key = jax.random.key(s.simulation.seed)
    m = jax.jit(jax.vmap(lambda c: jaxftc.rollout_metrics(loop.replace(compensator=c), key)))(sel)
    assert float(m.tracking_rmse[1]) < 0.6 * float(m.tracking_rmse[0])
    assert not np.any(np.asarray(m.diverged) | np.asarray(m.nonfinite))
    assert math.isfinite(float(m.friction_estimate_rmse[1]))
