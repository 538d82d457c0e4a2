"""A run that goes non-finite or diverges is a failure: ``jaxftc simulate`` and ``jaxftc
reproduce`` say when and where in one line and exit 3, after writing their outputs (``jaxftc
tune``: tests/test_tuning_cli.py)."""

import json
import math

import numpy as np
import pytest

import jaxftc
from jaxftc import cli
from jaxftc.cli.commandline import EXIT_FAILED

# Whole commands, subprocesses or compiles of several programs: deselected by the quick tier
# (pytest -m "not slow"); the full suite, and CI, run them.
pytestmark = pytest.mark.slow


class _Traj:
    def __init__(self, state, sample_time=0.5):
        self.state = np.asarray(state, np.float64)
        self.time = np.arange(len(self.state)) * sample_time


class _Metrics:
    def __init__(self, nonfinite=False, diverged=False):
        self.nonfinite, self.diverged = np.bool_(nonfinite), np.bool_(diverged)


def _scenario(**overrides):
    return jaxftc.Scenario().with_overrides({"simulation.sample_time": 0.5, **overrides})


def test_a_healthy_run_has_no_failure():
    state = [[0.0, 0.0, 0.01 * k, 0.0] for k in range(6)]
    assert jaxftc.run_failure(_Traj(state), _Metrics(), _scenario()) is None


def test_a_non_finite_step_is_the_first_sample_of_the_frozen_state():
    state = [[0.0, 0.0, 0.0, 0.0], [0.1, 0, 0.2, 0], [0.3, 0, 0.5, 0]] + [[0.3, 0, 0.5, 0]] * 3
    f = jaxftc.run_failure(_Traj(state), _Metrics(nonfinite=True), _scenario())
    assert f["reason"] == "nonfinite" and f["time_s"] == 1.0
    assert f["state"] == [0.3, 0.0, 0.5, 0.0]
    assert "went non-finite in the step from t = 1 s to 1.5 s" in f["text"]
    assert "pole_angle = 0.5 rad" in f["text"] and "\n" not in f["text"]


def test_divergence_past_the_scenario_limit():
    s = _scenario(**{"simulation.state_limit": [math.inf, math.inf, 0.3, math.inf]})
    state = [[0, 0, 0.1, 0], [0, 0, 0.2, 0], [0, 0, 0.35, 0], [0, 0, 0.35, 0]]
    f = jaxftc.run_failure(_Traj(state), _Metrics(diverged=True), s)
    assert f["reason"] == "diverged" and f["time_s"] == 1.0
    assert "|pole_angle| = 0.35 rad > 0.3 rad, simulation.state_limit" in f["text"]


def test_divergence_past_the_plants_limit_where_the_scenario_sets_none():
    """The cart-pole's divergence_limits (5 m, 1 rad; the Monte Carlo's) apply where
    simulation.state_limit is inf; a finite state_limit replaces them."""
    state = [[0, 0, 0.5, 0], [0, 0, 1.2, 0], [0, 0, 3.0, 0]]
    f = jaxftc.run_failure(_Traj(state), _Metrics(), _scenario())
    assert f["reason"] == "diverged" and f["time_s"] == 0.5
    assert "|pole_angle| = 1.2 rad > 1 rad, the plant's divergence limit" in f["text"]
    wide = _scenario(**{"simulation.state_limit": [10.0, math.inf, 10.0, math.inf]})
    assert jaxftc.run_failure(_Traj(state), _Metrics(), wide) is None


SHORT = ["--set", "simulation.duration=0.5", "--set", "compensator.switch_on=0.25"]


@pytest.mark.parametrize(
    "overrides, words",
    [
        (["--set", "plant.cart_mass=1e308", *SHORT], "went non-finite in the step from t = 0 s"),
        (
            ["--set", "simulation.sample_time=0.5", "--set", "simulation.duration=40"],
            "diverged at t = 1 s: |pole_angle| = 1.17",
        ),
    ],
    ids=["nonfinite", "diverges"],
)
def test_simulate_exits_3_with_one_line_and_writes_its_outputs(overrides, words, tmp_path, capsys):
    out = tmp_path / "sim"
    assert cli.main(["simulate", *overrides, "--out", str(out)]) == EXIT_FAILED == 3
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("jaxftc: failed: the run "), err
    assert words in err, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failure"]["text"] in err
    assert (out / "trajectory.npz").exists() and (out / "trajectory.png").exists()


def test_reproduce_failure_names_the_recorded_run_and_the_sweep():
    """``jaxftc reproduce``'s four recorded runs are checked as simulate's run (when and
    where); its seed sweep, which records nothing, by the metrics' flags."""
    from jaxftc.cli.reproduce import _failure
    from jaxftc.compensators import KINDS
    from jaxftc.metrics import Metrics

    s = _scenario(**{"simulation.seed": 3})
    healthy = [[0.0, 0.0, 0.01 * k, 0.0] for k in range(6)]
    trajs = {k: _Traj(healthy) for k in KINDS}

    def metrics(shape, **flags):
        zeros = np.zeros(shape)
        m = {f: zeros for f in Metrics._fields}
        m.update({"nonfinite": np.zeros(shape, bool), "diverged": np.zeros(shape, bool)})
        m.update(flags)
        return Metrics(**m)

    ok, sweep = metrics(4), metrics((4, 2))
    assert _failure(trajs, ok, sweep, s, 2) is None
    bad = np.zeros((4, 2), bool)
    bad[KINDS.index("model"), 1] = True
    f = _failure(trajs, ok, metrics((4, 2), diverged=bad), s, 2)
    assert f["runs"] == {} and f["sweep"] == {"model": [4]}
    assert f["text"] == (
        "reproduce: 1 of 8 runs of the seed sweep failed (non-finite or past "
        "simulation.state_limit; first: model seed 4)"
    )
    trajs["nlga"] = _Traj([[0, 0, 0.5, 0], [0, 0, 1.2, 0], [0, 0, 3.0, 0]])
    f = _failure(trajs, ok, sweep, s, 2)
    assert list(f["runs"]) == ["nlga"] and f["text"].startswith(
        "reproduce: the nlga run diverged at t = 0.5 s: |pole_angle| = 1.2 rad > 1 rad"
    )


def test_reproduce_exits_3_with_one_line_and_writes_its_outputs(tmp_path, capsys):
    out = tmp_path / "rep"
    argv = ["reproduce", "--set", "plant.cart_mass=1e308", *SHORT, "--seeds", "2"]
    assert cli.main([*argv, "--out", str(out)]) == EXIT_FAILED
    err = capsys.readouterr().err.splitlines()
    assert [ln for ln in err if not ln.startswith("jaxftc reproduce: ")] == [err[-1]], err
    assert err[-1].startswith(
        "jaxftc: failed: reproduce: the none run went non-finite in the step from t = 0 s"
    ), err
    assert "the nlga, model, oracle runs failed too; 8 of 8 runs of the seed sweep" in err[-1]
    result = json.loads((out / "metrics.json").read_text())
    assert result["failure"]["text"] in err[-1]
    assert set(result["failure"]["runs"]) == {"none", "nlga", "model", "oracle"}
    assert (out / "metrics.md").read_text().startswith("**Failed**: reproduce: the none run")
    assert len(result["figures"]) == 4 and (out / "trajectories.npz").exists()
