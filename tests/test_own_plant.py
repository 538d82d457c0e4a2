"""Bring your own plant: a plant defined only in this file (a carriage on an incline, with a
non-zero equilibrium input) goes through simulate, jax.grad, the Monte Carlo and the tuner
without touching jaxftc; every example script under docs/examples/ runs as a user runs it."""

import math
import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxftc
from jaxftc.plants import Parameter, Plant, State

# Whole commands, subprocesses or compiles of several programs: deselected by the quick tier
# (pytest -m "not slow"); the full suite, and CI, run them.
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]


class InclineParams(NamedTuple):
    mass: jax.Array  # kg
    slope: jax.Array  # g sin(alpha), m/s^2


@dataclass(frozen=True)
class Incline(Plant):
    """M dv/dt = u - F(v) - M g sin(alpha): gravity drift, so the LQR equilibrium needs u0."""

    name: ClassVar = "test_incline"
    title: ClassVar = "carriage on an incline"
    states: ClassVar = (State("position", "m"), State("velocity", "m/s"))
    parameters: ClassVar = (
        Parameter("mass", 2.0, "kg", "M", plant_default=2.2),
        Parameter("slope", 1.0, "m/s^2", "g sin(alpha)"),
    )
    Params: ClassVar = InclineParams
    velocity_index: ClassVar = 1
    input_unit: ClassVar = "N"
    output_name, output_unit = "position", "m"
    excursion_name, excursion_unit = "velocity", "m/s"
    divergence_limits: ClassVar = (2.0, math.inf)

    def drift(self, x, p):
        return (x[1], -p.slope + 0.0 * x[1])

    def input_field(self, x, p):
        return (jnp.zeros_like(p.mass), 1.0 / p.mass)

    def disturbance_field(self, x, p):
        return (jnp.zeros_like(p.mass), jnp.zeros_like(p.mass))

    def decoupled_output(self, x, p):
        return x[1]

    def tracked_output(self, x):
        return x[0]

    def reference_state(self, r, r_dot):
        return (r, r_dot)

    def equilibrium(self, p):
        return np.zeros(2), p.mass * p.slope  # traceable: ClosedLoop.redesign differentiates it

    def scenario_defaults(self):
        return {
            "friction": {"coulomb": 0.5, "static": 0.8, "viscous": 1.0, "stribeck_velocity": 0.02},
            "reference": {"kind": "sine", "amplitude": 0.1, "period": 4.0, "feedforward": True},
            "controller": {"state_weight": [1e3, 1.0], "input_weight": 1e-2},
            "noise": {"state_std": [1e-5, 1e-3]},
            "disturbance": {"std": 0.0},
            "simulation": {"duration": 8.0},
            "compensator": {"switch_on": 4.0},
        }


@pytest.fixture(scope="module")
def scenario():
    return jaxftc.default_scenario(Incline())


def test_design_and_lqr_follow_the_plant(scenario):
    loop = jaxftc.build(scenario)
    a, b = jaxftc.lqr.linearize(Incline(), (2.0, 1.0))
    np.testing.assert_allclose(a, [[0, 1], [0, 0]], atol=1e-15)
    np.testing.assert_allclose(b, [[0], [0.5]], atol=1e-15)
    assert loop.params.gain.shape == (2,) and np.all(np.asarray(loop.params.gain) > 0)


def test_simulate_compensates(scenario):
    rmse = {}
    for kind in ("none", "nlga"):
        _, m = jaxftc.simulate(scenario.with_overrides({"compensator.kind": kind}))
        assert not (bool(m.diverged) or bool(m.nonfinite))
        rmse[kind] = float(m.tracking_rmse)
    assert rmse["nlga"] < rmse["none"]


def test_grad_through_the_loop_matches_finite_differences(scenario):
    loop = jaxftc.build(scenario.with_overrides({"friction.smoothing": 1e-2}))
    key = jax.random.key(1)

    def rmse(beta):
        f = loop.params.filter._replace(forgetting_factor=beta)
        return jaxftc.rollout_metrics(loop.replace(filter=f), key).tracking_rmse

    value_and_grad = jax.jit(jax.value_and_grad(rmse))  # one program: values and gradient
    g = float(value_and_grad(12.0)[1])
    h = 1e-4
    fd = float((value_and_grad(12.0 + h)[0] - value_and_grad(12.0 - h)[0]) / (2 * h))
    assert g != 0 and g == pytest.approx(fd, rel=1e-4)


def test_monte_carlo_and_tuning_run_on_it(scenario, tmp_path):
    montecarlo = pytest.importorskip("montecarlo")
    tuning = pytest.importorskip("tuning")
    table = {"runs": 6, "chunk_size": 3, "duration": 2.0, "envelope_runs": 2}
    table["plant.mass"] = {"family": "uniform", "low": 0.9, "high": 1.1}
    cfg = montecarlo.from_tables(scenario, table)
    summary = montecarlo.run(cfg, tmp_path / "mc", progress=False)
    assert summary["runs"] == 6 and summary["compensators"]["nlga"]["failure_rate"] == 0.0
    cols = montecarlo.report.read_csv(tmp_path / "mc" / "runs.csv")
    assert np.all((cols["plant.mass"] >= 0.9) & (cols["plant.mass"] <= 1.1))

    run_scenario, dist = tuning.monte_carlo_setting(scenario, {"duration": 2.0})
    config = tuning.TuningConfig(steps=3, batch=2, heldout_batch=2, grid=0)
    result = tuning.tune(run_scenario, config, dist, out=tmp_path / "tune", log=None)
    assert set(result["tuned"]) == {"filter.forgetting_factor", "filter.bandwidth"}
    assert (tmp_path / "tune" / "tuned.toml").exists()


EXAMPLES = sorted((ROOT / "docs" / "examples").glob("*.py"))


def user_environment(home) -> dict:
    """What a user's shell gives a script: no conftest settings, no JAX or XLA variables."""
    path = os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])
    return {"PATH": path, "HOME": str(home), "LANG": "C.UTF-8", "MPLBACKEND": "Agg"}


def test_the_examples_are_found():
    assert "own_plant.py" in [p.name for p in EXAMPLES]


@pytest.mark.slow
@pytest.mark.parametrize("script", EXAMPLES, ids=lambda p: p.name)
def test_example_script_runs_as_a_user_runs_it(script, tmp_path):
    """``python docs/examples/<script>`` in a fresh process with a user's environment (x64 is
    the script's choice, not conftest's), from a scratch directory for its outputs."""
    result = subprocess.run(
        [sys.executable, str(script)],
        cwd=tmp_path,
        env=user_environment(tmp_path),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    if script.name == "own_plant.py":
        rmse = dict(re.findall(r"^(none|nlga): tracking RMSE (\S+) rad$", result.stdout, re.M))
        assert float(rmse["nlga"]) < float(rmse["none"]), result.stdout
        assert (tmp_path / "out" / "arm_montecarlo" / "summary.json").exists()
        assert (tmp_path / "out" / "arm_tune" / "tuned.toml").exists()
