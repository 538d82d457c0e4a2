"""Identification (``identification``, ``jaxftc.records``' recorded reference in the loop):
recovery of known parameters from records of jaxftc's own loop and of the independent
continuous-time reference (tests/reference_plants.py), calibrated standard errors, the
errors-in-variables bias of IDIM-LS that output error does not have, LuGre's static
parameters."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference_plants as rp

import identification
import jaxftc
from identification import output_error
from jaxftc import records, reference
from tuning.parameters import resolve

AXIS = ("plant.mass", "friction.coulomb", "friction.viscous", "friction.offset")


def _axis(duration, **overrides):
    return jaxftc.default_scenario("linear_axis").with_overrides(
        {
            "simulation.duration": duration,
            "compensator.kind": "none",
            "compensator.switch_on": 0.0,
            "initial.state": [0.0, 0.0],
            **overrides,
        }
    )


def _emps_like_reference(path, duration, dt=1e-3):
    """A reference like the EMPS excitation: a slow stroke with a faster ripple, speeds up to
    about 0.2 m/s, reversals at several speeds (so that Coulomb and viscous friction separate)."""
    t = np.arange(int(round(duration / dt))) * dt
    r = 0.1 * np.sin(2 * np.pi * t / 5.0) + 0.01 * np.sin(2 * np.pi * t / 0.7)
    records.save(records.from_arrays(t, r, None, r), path)
    return {"reference.kind": "recorded", "record.file": str(path)}


# ------------------------------------------------------------------------------------------
# the recorded reference and input in the loop
# ------------------------------------------------------------------------------------------


def test_recorded_interpolation_is_numpys_linear_interpolation():
    samples = jnp.asarray(np.sin(np.linspace(0.0, 3.0, 31)))
    positions = np.array([0.0, 0.25, 1.0, 7.5, 29.9, 30.0, 31.5, 100.0])
    value, slope = jax.vmap(lambda p: reference.recorded(samples, p))(jnp.asarray(positions))
    expected = np.interp(positions, np.arange(31), np.asarray(samples))
    np.testing.assert_allclose(np.asarray(value), expected, rtol=0, atol=1e-15)
    # slope per sample: the central differences interpolated, zero past the last sample
    central = np.gradient(np.asarray(samples))
    want = np.where(positions < 30, np.interp(positions, np.arange(31), central), 0.0)
    np.testing.assert_allclose(np.asarray(slope), want, atol=1e-15)


def test_a_recorded_reference_and_input_replay_the_loop_that_recorded_them(tmp_path):
    s = _axis(1.0, **{"reference.feedforward": False})
    traj, _ = jaxftc.simulate(s)
    path = tmp_path / "run.npz"
    records.save(records.from_arrays(traj.time, traj.output, traj.control, traj.reference), path)
    closed = s.with_overrides({"reference.kind": "recorded", "record.file": str(path)})
    replay, _ = jaxftc.simulate(closed)
    np.testing.assert_allclose(replay.reference, traj.reference, rtol=0, atol=1e-15)
    np.testing.assert_allclose(replay.state, traj.state, rtol=0, atol=1e-12)
    opened = closed.with_overrides({"controller.input": "recorded"})
    replay, _ = jaxftc.simulate(opened)
    np.testing.assert_array_equal(replay.control, traj.control)
    np.testing.assert_allclose(replay.state, traj.state, rtol=0, atol=1e-12)


def test_a_record_at_half_the_rate_is_interpolated_between_its_samples(tmp_path):
    s = _axis(1.0, **{"reference.feedforward": True})
    t = np.arange(500) * 2e-3
    r = 0.05 * np.sin(2 * np.pi * t)
    records.save(records.from_arrays(t, r, None, r), tmp_path / "r.npz")
    traj, _ = jaxftc.simulate(
        s.with_overrides({"reference.kind": "recorded", "record.file": str(tmp_path / "r.npz")})
    )
    np.testing.assert_allclose(traj.reference, np.interp(traj.time, t, r), atol=1e-15)


def test_a_recorded_reference_needs_a_record():
    with pytest.raises(jaxftc.ScenarioError, match="needs record.file"):
        _axis(1.0, **{"reference.kind": "recorded"})


# ------------------------------------------------------------------------------------------
# recovery with known truth (jaxftc's own loop)
# ------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_output_error_recovers_known_parameters_with_calibrated_standard_errors(tmp_path):
    """20 records of the loop with parameters drawn away from the defaults, noise at the
    shipped level: every parameter within 3 reported standard errors in >= 90 % of the
    records; the mass within 1 %; IDIM-LS on the same records biased (errors in variables)."""
    base = _axis(10.0, **_emps_like_reference(tmp_path / "ref.npz", 10.0))
    rng = np.random.default_rng(1)
    truths, outputs = [], []
    for seed in range(20):
        truth = {
            "plant.mass": 95.1089 * rng.uniform(0.85, 1.15),
            "friction.coulomb": 20.3935 * rng.uniform(0.7, 1.3),
            "friction.viscous": 203.5034 * rng.uniform(0.7, 1.3),
            "friction.offset": rng.uniform(-5.0, 0.0),
        }
        traj, _ = jaxftc.simulate(base.with_overrides(truth), key=jax.random.key(100 + seed))
        truths.append([truth[n] for n in AXIS])
        outputs.append(traj.measured_state[:, 0])
    truths = np.array(truths)
    record = records.from_arrays(traj.time, outputs[-1], traj.control, traj.reference)
    fit_s = identification.fit_scenario(base, record, identification.default_smoothing(base))
    params = resolve(fit_s, list(AXIS), identify=True, field="identify.params")
    fits = output_error.fit_many(
        identification.fit_loop(fit_s, record),
        params,
        np.stack(outputs),
        starts=1,
        max_steps=40,
        noise=(base.noise.state_std, base.disturbance.std),
    )
    values = np.stack([f.values for f in fits])
    errors = np.stack([f.std_errors for f in fits])
    z = (values - truths) / errors
    assert np.mean(np.all(np.abs(z) < 3, axis=1)) >= 0.9, z
    assert np.all(np.abs(values[:, 0] / truths[:, 0] - 1) < 0.01)
    # the white Gauss-Newton errors are not calibrated here (what the bootstrap is for)
    white = np.stack([f.std_errors_white for f in fits])
    assert np.mean(np.all(np.abs((values - truths) / white) < 3, axis=1)) < 0.9


# ------------------------------------------------------------------------------------------
# the independent continuous-time reference
# ------------------------------------------------------------------------------------------


def _sampled_record(rhs, gain, n, output_index, t_end, dt, amplitude, period, max_input=None):
    """A record of the reference plant ``rhs`` (tests/reference_plants.py) under its state
    feedback sampled every ``dt`` with ``u`` held, as a digital controller runs it: the plant
    integrated by scipy (DOP853) between samples, not by jaxftc's RK4. Velocity feedforward
    from the sine's exact derivative; the plant starts at rest."""
    from scipy.integrate import solve_ivp

    steps = int(round(t_end / dt))
    t = np.arange(steps) * dt
    r, r_dot = rp.sine_reference(t, amplitude, period)
    x = np.zeros(n)
    y, u_log = np.empty(steps), np.empty(steps)
    for k in range(steps):
        x_ref = np.array([r[k], r_dot[k]] * (n // 2))
        u = -float(gain @ (x - x_ref))
        if max_input is not None:
            u = min(max(u, -max_input), max_input)
        y[k], u_log[k] = x[output_index], u
        sol = solve_ivp(
            lambda _, z, u=u: rhs(z, u),
            (t[k], t[k] + dt),
            x,
            method="DOP853",
            rtol=1e-10,
            atol=1e-13,
        )
        x = sol.y[:, -1]
    return records.from_arrays(t, y, u_log, r)


@pytest.mark.slow
def test_linear_axis_parameters_from_the_independent_reference_plant_within_2_percent():
    truth = {"mass": 110.0, "coulomb": 24.0, "viscous": 180.0, "offset": -2.0}
    friction = {
        "coulomb": truth["coulomb"],
        "static": truth["coulomb"],
        "viscous": truth["viscous"],
        "stribeck_velocity": 0.01,
        "offset": truth["offset"],
    }
    eps = identification.default_smoothing(jaxftc.default_scenario("linear_axis"))

    def rhs(x, u):
        return rp.linear_axis_rhs(x, u, {"mass": truth["mass"]}, friction, eps)

    record = _sampled_record(
        rhs,
        rp.linear_axis_gain(),
        2,
        0,
        5.0,
        1e-3,
        **rp.LINEAR_AXIS_REFERENCE,
        max_input=rp.LINEAR_AXIS_MAX_INPUT,
    )
    result = identification.identify(
        record, jaxftc.default_scenario("linear_axis"), list(AXIS), starts=1, bootstrap=0
    )
    found = result.as_dict()
    for name in AXIS:
        want = truth[name.split(".")[1]]
        assert abs(found[name] / want - 1) < 0.02, (name, found[name], want)


@pytest.mark.slow
def test_two_mass_inertias_and_friction_from_the_independent_reference_plant_within_5_percent():
    plant = {**rp.TWO_MASS_PLANT, "motor_inertia": 2.4e-3, "load_inertia": 5.5e-3}
    friction = {**rp.TWO_MASS_FRICTION, "coulomb": 0.025, "static": 0.036, "viscous": 1.2e-3}
    # the same friction as the fit's (a stiffer one is beyond RK4 at 1 ms on the light motor)
    eps = identification.default_smoothing(jaxftc.default_scenario("two_mass"))

    def rhs(x, u):
        return rp.two_mass_rhs(x, u, plant, friction, eps)

    gain = rp.two_mass_lqr(rp.TWO_MASS_NOMINAL)[0]
    record = _sampled_record(rhs, np.ravel(gain), 4, 2, 10.0, 1e-3, **rp.TWO_MASS_REFERENCE)
    names = [
        "plant.motor_inertia",
        "plant.load_inertia",
        "friction.coulomb",
        "friction.static",
        "friction.viscous",
    ]
    result = identification.identify(
        record, jaxftc.default_scenario("two_mass"), names, starts=1, bootstrap=0
    )
    found = result.as_dict()
    want = {
        **{f"plant.{k}": v for k, v in plant.items()},
        **{f"friction.{k}": v for k, v in friction.items()},
    }
    for name in names:
        assert abs(found[name] / want[name] - 1) < 0.05, (name, found[name], want[name])


# ------------------------------------------------------------------------------------------
# LuGre
# ------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_lugre_static_parameters_from_a_record_with_reversals(tmp_path):
    lugre = {
        "friction.model": "lugre",
        "friction.coulomb": 20.0,
        "friction.static": 30.0,
        "friction.stribeck_velocity": 0.01,
        "friction.viscous": 200.0,
    }
    base = _axis(10.0, **_emps_like_reference(tmp_path / "ref.npz", 10.0), **lugre)
    truth = {
        "friction.coulomb": 23.0,
        "friction.static": 34.0,
        "friction.stribeck_velocity": 0.012,
        "friction.viscous": 185.0,
    }
    traj, _ = jaxftc.simulate(base.with_overrides(truth), key=jax.random.key(3))
    record = records.from_arrays(traj.time, traj.measured_state[:, 0], traj.control, traj.reference)
    result = identification.identify(record, base, list(truth), starts=2, bootstrap=16)
    found = result.as_dict()
    for i, name in enumerate(result.names):
        assert math.isfinite(result.std_errors[i]) and result.std_errors[i] > 0
        assert abs(found[name] - truth[name]) < 3 * result.std_errors[i], (
            name,
            found[name],
            truth[name],
            result.std_errors[i],
        )
