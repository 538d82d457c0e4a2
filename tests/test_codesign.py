"""The LQR gain as a function of leaves (ClosedLoop.redesign, jaxftc.lqr.design): equal to
control.lqr's for every shipped plant, derivatives against central finite differences of the
python-control design, refusals of ill-posed weights before any compile, Monte Carlo over the
nominal model, and `jaxftc tune` co-designing controller weights with the filter gains."""

import math
import subprocess
import sys
import time
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxftc
from jaxftc.distribution import Distribution, sample
from jaxftc.plants import Parameter, Plant, State

# Whole commands, subprocesses or compiles of several programs: deselected by the quick tier
# (pytest -m "not slow"); the full suite, and CI, run them.
pytestmark = pytest.mark.slow

LQR_PLANTS = ("cart_pole", "two_mass")


@pytest.mark.parametrize("name", [*LQR_PLANTS, "linear_axis"])
def test_redesign_equals_control_lqr(name):
    s = jaxftc.default_scenario(name)
    if name == "linear_axis":  # its default is the explicit cascade gain: redesign keeps it
        loop = jaxftc.build(s)
        assert not loop.config.lqr and loop.redesign() is loop
        s = s.with_overrides({"controller.gain": None})
    loop = jaxftc.build(s)
    k = jax.jit(lambda lp: lp.redesign())(loop).params.gain
    np.testing.assert_allclose(k, loop.params.gain, rtol=1e-10, atol=0)


def _gain_fd(s, field, h, index=None):
    """Central difference of the control.lqr gain of build(s) in one scenario field."""
    section, key = field.split(".")
    base = getattr(getattr(s, section), key)

    def with_value(v):
        if index is None:
            return jaxftc.build(s.with_overrides({field: v})).params.gain
        values = list(base)
        values[index] = v
        return jaxftc.build(s.with_overrides({field: values})).params.gain

    x = base if index is None else base[index]
    return (np.asarray(with_value(x * (1 + h))) - np.asarray(with_value(x * (1 - h)))) / (2 * h * x)


@pytest.mark.parametrize("name", LQR_PLANTS)
def test_gain_derivatives_match_finite_differences(name):
    s = jaxftc.default_scenario(name)
    loop = jaxftc.build(s)
    p = loop.params

    def gain(**leaves):
        return loop.replace(**leaves).redesign().params.gain

    h = 1e-6
    # Jitted: op by op, the Riccati solve's derivatives take six times as long.
    dk_dr = jax.jit(jax.jacfwd(lambda r: gain(input_weight=r)))(p.input_weight)
    fd = _gain_fd(s, "controller.input_weight", h)
    np.testing.assert_allclose(dk_dr, fd, rtol=1e-6, atol=1e-8 * np.abs(fd).max())
    dk_dq = jax.jit(jax.jacfwd(lambda q: gain(state_weight=q)))(p.state_weight)
    # Each gain entry's difference carries rounding of about eps |K_i| / h (the two solves);
    # where the derivative is an exact zero (K_0 ignores Q_j) that is all fd holds (4e-10 on
    # one machine, 0 on another), so the tolerance is per entry, with a margin of 16.
    rounding = 16 * np.finfo(np.float64).eps * np.abs(np.asarray(p.gain)) / h
    for j in range(len(p.state_weight)):
        fd = _gain_fd(s, "controller.state_weight", h, index=j)
        atol = np.maximum(1e-8 * np.abs(fd).max(), rounding)
        err = np.abs(np.asarray(dk_dq[:, j]) - fd)
        assert np.all(err <= atol + 1e-6 * np.abs(fd)), (j, dk_dq[:, j], fd, atol)
    key = s.plant_model.parameter_names[0]  # cart_mass, motor_inertia

    def by_nominal(v):
        return gain(nominal=p.nominal._replace(**{key: v}))

    dk_dm = jax.jit(jax.jacfwd(by_nominal))(getattr(p.nominal, key))
    fd = _gain_fd(s, f"nominal.{key}", h)
    np.testing.assert_allclose(dk_dm, fd, rtol=1e-6, atol=1e-8 * np.abs(fd).max())


class _Params(NamedTuple):
    mass: jax.Array


@dataclass(frozen=True)
class _Unreachable(Plant):
    """An unstable mode the input cannot reach: x1' = x1, M x2' = u - F."""

    name: ClassVar = "test_unreachable"
    title: ClassVar = "unreachable unstable mode"
    states: ClassVar = (State("drift", "1"), State("velocity", "m/s"))
    parameters: ClassVar = (Parameter("mass", 1.0, "kg", "M"),)
    Params: ClassVar = _Params
    velocity_index: ClassVar = 1
    input_unit: ClassVar = "N"
    output_name, output_unit = "velocity", "m/s"
    excursion_name, excursion_unit = "velocity", "m/s"
    divergence_limits: ClassVar = (math.inf, math.inf)

    def drift(self, x, p):
        return (x[0], 0.0 * x[1])

    def input_field(self, x, p):
        return (jnp.zeros_like(p.mass), 1.0 / p.mass)

    def disturbance_field(self, x, p):
        return (jnp.zeros_like(p.mass), jnp.zeros_like(p.mass))

    def decoupled_output(self, x, p):
        return x[1]

    def tracked_output(self, x):
        return x[1]

    def reference_state(self, r, r_dot):
        return (jnp.zeros_like(r), r)


def test_ill_posed_lqr_problems_are_refused_before_compiling():
    s = jaxftc.Scenario()
    with pytest.raises(jaxftc.ScenarioError, match=r"controller.input_weight = 0.0: must be > 0"):
        s.with_overrides({"controller.input_weight": 0.0})
    with pytest.raises(jaxftc.ScenarioError, match=r"controller.state_weight\[1\] = -1.0"):
        s.with_overrides({"controller.state_weight": [1, -1, 1, 1]})
    zero_q = s.with_overrides({"controller.state_weight": [0, 0, 0, 0]})
    with pytest.raises(jaxftc.ScenarioError, match=r"LQR design: .*unobservable mode"):
        jaxftc.build(zero_q)  # the cart's double integrator is invisible to Q = 0
    with pytest.raises(jaxftc.ScenarioError, match=r"LQR design: .*not stabilisable.*eigenvalue 1"):
        jaxftc.build(jaxftc.default_scenario(_Unreachable()))


def test_cli_refuses_an_ill_posed_lqr_in_one_line():
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "jaxftc", "simulate", "--set", "controller.state_weight=[0,0,0,0]"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    elapsed = time.perf_counter() - t0
    lines = [ln for ln in proc.stderr.splitlines() if "warning: command" not in ln]
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert "controller.state_weight" in lines[0] and "unobservable" in lines[0]
    assert elapsed < 60  # a process start and the NumPy checks; nothing is compiled


def test_monte_carlo_over_the_nominal_model_redesigns_each_run():
    s = jaxftc.Scenario()
    loop = jaxftc.build(s)
    dist = Distribution.from_table(
        {"nominal": {"cart_mass": {"family": "uniform", "low": 0.8, "high": 1.2}}}
    )
    keys = jax.random.split(jax.random.key(4), 3)
    new, draws = jax.jit(jax.vmap(lambda k: sample(dist, loop, k)))(keys)
    for i in range(3):
        m = float(new.params.nominal.cart_mass[i])
        assert m == pytest.approx(float(draws["nominal.cart_mass"][i]))
        ref = jaxftc.build(s.with_overrides({"nominal.cart_mass": m})).params.gain
        np.testing.assert_allclose(new.params.gain[i], ref, rtol=1e-10)
    # the simulated plant is still drawn around the scenario's nominal model, not the drawn one
    np.testing.assert_allclose(
        new.params.plant.cart_mass, draws["plant.cart_mass"] * loop.params.nominal.cart_mass
    )


def test_tuning_controller_weights_prices_the_effort(tmp_path):
    tuning = pytest.importorskip("tuning")
    run_scenario, dist = tuning.monte_carlo_setting(jaxftc.Scenario(), {"duration": 1.0})
    names = ["controller.state_weight", "controller.input_weight", "filter.beta"]
    table = {"params": names, "steps": 2, "batch": 2, "heldout_batch": 2, "grid": 0}
    table["objective"] = {"tracking": 1.0}
    config = tuning.TuningConfig.from_table(table)
    result = tuning.tune(run_scenario, config, dist, out=tmp_path, log=None)
    weights = result["objective"]["weights"]
    # no effort term asked for: one is added, worth EFFORT_SHARE of the objective at the start
    from tuning.run import EFFORT_SHARE

    start = result["evaluation"]["training_smooth"]["initial"]
    share = weights["control_effort"] * start["control_effort_rms"] ** 2
    assert share == pytest.approx(EFFORT_SHARE / (1 + EFFORT_SHARE) * start["objective"], rel=1e-9)
    assert set(result["tuned"]) == {
        *(f"controller.state_weight[{j}]" for j in range(4)),
        "controller.input_weight",
        "filter.forgetting_factor",
    }
    tuned, _ = jaxftc.load_scenario(tmp_path / "tuned.toml")
    assert tuned.controller.input_weight == result["tuned"]["controller.input_weight"]
    assert tuned.controller.state_weight[2] == result["tuned"]["controller.state_weight[2]"]
    with pytest.raises(jaxftc.ScenarioError, match=r"controller.gain is set"):
        tuning.resolve(jaxftc.default_scenario("linear_axis"), ["controller.input_weight"])
