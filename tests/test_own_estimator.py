"""Bring your own estimator: an estimator defined only in this file (the extended state observer
discretised by forward Euler instead of exactly) is registered and goes through the scenario,
simulate, the Monte Carlo, the tuner and the comparison without touching jaxftc.

It is the continuous-time observer of :mod:`jaxftc.estimators.eso` (both error poles at
``-w``), so its estimate must follow the shipped ESO's to ``O(w T)`` and compensate as well."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxftc
from jaxftc import estimators
from jaxftc.estimators import Estimator, Gain

# Whole commands, subprocesses or compiles of several programs: deselected by the quick tier
# (pytest -m "not slow"); the full suite, and CI, run them.
pytestmark = pytest.mark.slow


class EulerParams(NamedTuple):
    bandwidth: jax.Array  # w > 0, rad/s


class EulerState(NamedTuple):
    output: jax.Array  # y_hat
    fault: jax.Array  # f_hat


@dataclasses.dataclass(frozen=True)
class EulerESO(Estimator):
    """y_hat' = M1 f_hat + M2 + 2 w (y - y_hat), f_hat' = w^2 (y - y_hat) / M1, forward Euler."""

    name = "test_euler_eso"
    doc = "extended state observer by forward Euler"
    divides_by_m1 = True
    gains = (Gain("bandwidth", 18.6, "rad/s", "observer bandwidth w (both poles at -w)"),)
    Params = EulerParams

    def coefficients(self, params, sample_time):
        return (params.bandwidth, sample_time)

    def init(self, params, coeffs):
        zero = jnp.zeros_like(params.bandwidth)
        return EulerState(zero, zero)

    def update(self, state, output, m1, m2, coeffs):
        w, t = coeffs
        error = output - state.output
        return EulerState(
            state.output + t * (m1 * state.fault + m2 + 2.0 * w * error),
            state.fault + t * w**2 * error / m1,
        )

    def friction_estimate(self, state):
        return -state.fault


@pytest.fixture(scope="module")
def registered():
    estimators.register(EulerESO())
    yield "test_euler_eso"
    estimators.unregister("test_euler_eso")


@pytest.fixture(scope="module")
def scenario(registered):
    return jaxftc.default_scenario("linear_axis").with_overrides(
        {"simulation.duration": 6.0, "compensator.switch_on": 2.0}
    )


def test_it_is_known_to_the_scenario_and_the_registry(registered, scenario):
    assert registered in estimators.kinds() and registered in estimators.names()
    s = scenario.with_overrides({"compensator.kind": registered, f"{registered}.bandwidth": 25.0})
    assert getattr(s, registered).bandwidth == 25.0
    assert f"[{registered}]" in s.to_toml()
    assert jaxftc.load_scenario(None, [f"compensator.kind={registered}"])[0].compensator.kind == (
        registered
    )
    assert estimators.color(registered) == estimators.color(registered)  # a colour, stable
    with pytest.raises(jaxftc.ScenarioError, match=r"test_euler_eso.bandwidth = -1"):
        scenario.with_overrides({f"{registered}.bandwidth": -1})


def test_simulate_follows_the_exact_observer_and_compensates(registered, scenario):
    out = {}
    for kind in ("none", "eso", registered):
        traj, m = jaxftc.simulate(scenario.with_overrides({"compensator.kind": kind}))
        assert not (bool(m.diverged) or bool(m.nonfinite))
        out[kind] = (traj, float(m.tracking_rmse))
    late = out["eso"][0].time > 3.0
    mine, exact = out[registered][0].estimate[late], out["eso"][0].estimate[late]
    scale = np.max(np.abs(exact))
    assert np.max(np.abs(mine - exact)) < 0.1 * scale  # O(w T) = 0.02 of the transient
    assert out[registered][1] < 0.5 * out["none"][1]


def test_monte_carlo_tuning_and_comparison_run_on_it(registered, scenario, tmp_path):
    import montecarlo
    import tuning

    table = {"runs": 4, "chunk_size": 2, "duration": 4.0, "envelope_runs": 2}
    table["compensators"] = ["none", "nlga", registered]
    cfg = montecarlo.from_tables(scenario, table)
    summary = montecarlo.run(cfg, tmp_path / "mc", progress=False)
    assert summary["compensators"][registered]["failure_rate"] == 0.0
    assert (tmp_path / "mc" / "runs.csv").exists()

    s = scenario.with_overrides({"compensator.kind": registered})
    run_scenario, dist = tuning.monte_carlo_setting(s, {"duration": 4.0})
    config = tuning.TuningConfig(
        params=(f"{registered}.bandwidth",), steps=2, batch=2, heldout_batch=2, grid=0
    )
    result = tuning.tune(run_scenario, config, dist, out=tmp_path / "tune", log=None)
    assert set(result["tuned"]) == {f"{registered}.bandwidth"}
    assert f"{registered}.bandwidth" in (tmp_path / "tune" / "tuned.toml").read_text()


def test_compare_ranks_it_beside_the_shipped_ones(registered, scenario, tmp_path):
    from tuning import compare

    cfg = compare.from_table(
        {"estimators": ["nlga", registered], "tune_steps": 2, "batch": 2, "runs": 4},
        ["linear_axis"],
    )
    assert registered in compare.CompareConfig(("linear_axis",)).estimators  # the default list
    board = compare.compare(
        cfg,
        {"linear_axis": scenario},
        {"linear_axis": {"duration": 4.0}},
        tmp_path / "compare",
        log=None,
        progress=False,
    )
    rows = board["plants"]["linear_axis"]
    assert {"none", "oracle", "nlga", registered} <= {e["estimator"] for e in rows}
    mine = {e["gains"]: e for e in rows if e["estimator"] == registered}
    assert set(mine) == {"default", "tuned"} and mine["tuned"]["failed"] == 0
    assert set(mine["tuned"]["gain_values"]) == {f"{registered}.bandwidth"}
