"""``jaxftc tune`` / ``python -m tuning``: bad input is one line and exit 2; a tiny end-to-end
run writes every output, and its scenario TOML is accepted by ``jaxftc``."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from jaxftc.scenario import load
from tuning.cli import main

# Whole commands, subprocesses or compiles of several programs: deselected by the quick tier
# (pytest -m "not slow"); the full suite, and CI, run them.
pytestmark = pytest.mark.slow

# The runs take the Monte Carlo horizon (montecarlo.*); tuned.toml keeps the scenario as given.
TINY = [
    "--set",
    "simulation.duration=2.0",
    "--set",
    "compensator.switch_on=1.0",
    "--set",
    "montecarlo.duration=1.0",
    "--set",
    "montecarlo.switch_on=0.5",
    "--batch",
    "2",
    "--heldout-batch",
    "2",
    "--steps",
    "3",
    "--grid",
    "2",
    "--quiet",
]


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--params", "filter.foo"], "unknown parameter 'filter.foo'"),
        (["--params", "filter.beta,friction.smoothing"], "'friction.smoothing' cannot be tuned"),
        (["--learning-rate", "0"], "tuning.learning_rate = 0.0: must be > 0"),
        (["--learning-rate", "-0.5"], "tuning.learning_rate = -0.5"),
        (["--steps", "0"], "tuning.steps = 0: must be an integer >= 1"),
        (["--steps", "-4"], "tuning.steps = -4"),
        (["--set", "tuning.steps=0"], "tuning.steps = 0"),
        (["--bound", "filter.beta=100,1"], "tuning.bounds.filter.beta = \\[100.0, 1.0\\]"),
        (["--set", 'tuning.bounds={"filter.lam" = [50, 2]}'], "bounds are inverted"),
        (["--bound", "filter.beta=1"], "--bound 'filter.beta=1': must look like NAME=LOW,HIGH"),
        (["--batch", "0"], "tuning.batch = 0"),
        (["--objective", "speed"], "unknown term 'speed'"),
        (["--set", "montecarlo.plant.cart_mass=-1"], "montecarlo.plant.cart_mass"),
        (["--set", "montecarlo.duration=0"], "montecarlo.duration = 0"),
        (["--set", "filter.bandwidth=-1"], "filter.bandwidth = -1"),
        (["--steps", "many"], "argument --steps: invalid int value"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(argv, match, capsys, tmp_path):
    try:
        rc = main(argv + ["--out", str(tmp_path / "x")])
    except SystemExit as e:  # argparse's own errors (a non-integer --steps)
        rc = e.code
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and err.endswith("\n")
    assert re.search(match, err), err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("cmd", [["-m", "jaxftc.cli", "tune"], ["-m", "tuning"]])
def test_console_commands_exit_2_on_bad_input(cmd):
    proc = subprocess.run(
        [sys.executable, *cmd, "--steps", "0"], capture_output=True, text=True, timeout=120
    )
    lines = [ln for ln in proc.stderr.splitlines() if "warning: command" not in ln]
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1 and "tuning.steps = 0" in lines[0]


def test_end_to_end_tiny_run(tmp_path, capsys):
    out = tmp_path / "tune"
    rc = main(TINY + ["--out", str(out), "--json"])
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    for f in ("tuned.json", "loss_curve.png", "landscape.png", "tuned.toml"):
        assert (out / f).stat().st_size > 0, f
    assert report == json.loads((out / "tuned.json").read_text())
    assert set(report["tuned"]) == {"filter.forgetting_factor", "filter.bandwidth"}
    assert report["initial"] == {"filter.forgetting_factor": 12.0, "filter.bandwidth": 8.8}
    ev = report["evaluation"]
    for where in ("training_smooth", "training_exact", "heldout_exact"):
        assert ev[where]["initial"]["objective"] > 0 and ev[where]["tuned"]["objective"] > 0
    assert report["seeds"]["training"] == {"root_seed": 0, "runs": [0, 1]}
    assert report["seeds"]["heldout"] == {"root_seed": 1, "runs": [0, 1]}
    assert report["horizon"]["duration_s"] == 1.0 and report["objective"]["window_s"] == [0.5, 1.0]
    assert len(report["grid"]["objective"]) == 2
    assert report["optimisation"]["history"][0]["values"] == report["initial"]
    assert report["versions"]["jax"] and report["scenario"]["simulation"]["duration"] == 1.0
    assert report["scenario"]["simulation"]["state_limit"][2] == 1.0  # Monte Carlo's limit
    # the tuned scenario: what `jaxftc simulate --config` and `montecarlo --config` read
    scenario, _ = load(out / "tuned.toml")
    assert load(out / "tuned.toml", (), ("montecarlo",))[0] == scenario  # as montecarlo reads it
    assert scenario.filter.forgetting_factor == report["tuned"]["filter.forgetting_factor"]
    assert scenario.filter.bandwidth == report["tuned"]["filter.bandwidth"]
    assert scenario.friction.smoothing == 0.0 and scenario.simulation.duration == 2.0
    assert (
        scenario.with_overrides(
            {
                "filter.forgetting_factor": 12.0,
                "filter.bandwidth": 8.8,
            }
        )
        == load(None, ["simulation.duration=2.0", "compensator.switch_on=1.0"])[0]
    )
    # its inputs (what --resume reads) and the checkpoint of its steps
    saved = json.loads((out / "checkpoint.json").read_text())
    assert saved["complete"] and len(saved["evaluations"]) == 4 and len(saved["grid"]) == 4
    as_given = load(None, ["simulation.duration=2.0", "compensator.switch_on=1.0"])[0]
    assert load(out / "config.toml", (), ("montecarlo", "tuning"))[0] == as_given
    # --resume refuses, before anything is compiled, a run that is not the one there
    refusals = [
        (["--config", str(out / "config.toml"), "--steps", "4"], out, "tuning.steps = 3 there"),
        (["--out", str(tmp_path / "other")], out, "give one directory"),
        ([], tmp_path, "no tuning run there (no config.toml)"),
    ]
    for argv, where, words in refusals:
        capsys.readouterr()
        assert main(["--resume", str(where), *argv]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and words in err, err


def test_failed_runs_exit_3_with_one_line_and_the_outputs_written(tmp_path, capsys):
    """A failed run (non-finite or diverged) is exit 3 and one line saying which run, when and
    where. At the starting values nothing is tuned (tuned.json has the failure); in the final
    evaluation every output is written. (The same objective as the tiny run: compiled once.)"""
    out = tmp_path / "start"
    # (plant.gravity follows the scenario in the [montecarlo] distribution; the masses are drawn)
    assert main(TINY + ["--grid", "0", "--set", "plant.gravity=1e308", "--out", str(out)]) == 3
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(
        "jaxftc: failed: tune: training run 0 (root seed 0, smooth friction) with the starting "
        "values (filter.forgetting_factor = 12, filter.bandwidth = 8.8): the run went "
        "non-finite in the step from t = 0 s to 0.001 s"
    ), err
    assert "2 of 2 training runs failed there; nothing to tune" in err
    report = json.loads((out / "tuned.json").read_text())
    assert report["tuned"] is None and report["failure"]["text"] in err
    assert report["failure"]["failed_runs"] == [0, 1]

    # Held-out run 0 of root seed 4 starts at a pole angle of -0.0364 rad, past a 0.03 rad
    # limit; the training runs (root seed 0) stay below 0.018 rad.
    out = tmp_path / "heldout"
    limit = ["--set", "montecarlo.state_limit=[5, inf, 0.03, inf]", "--heldout-seed", "4"]
    assert main(TINY + ["--grid", "0", *limit, "--out", str(out)]) == 3
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(
        "jaxftc: failed: tune: held-out run 0 (root seed 4, exact friction) with the tuned values"
    ), err
    assert "the run diverged at t = 0 s: |pole_angle| = 0.03637" in err
    assert "> 0.03 rad, simulation.state_limit" in err and "1 of 2 held-out runs failed" in err
    report = json.loads((out / "tuned.json").read_text())
    assert report["failure"]["text"] in err
    assert report["failure"]["failed_runs"] == {
        "heldout_exact initial": [0],
        "heldout_exact tuned": [0],
    }
    assert report["evaluation"]["heldout_exact"]["tuned"]["failed_runs"] == 1
    for f in ("tuned.toml", "loss_curve.png", "checkpoint.json", "config.toml"):
        assert (out / f).stat().st_size > 0, f


def test_tuned_toml_runs_in_jaxftc_simulate(tmp_path):
    pytest.importorskip("jaxftc.cli.plots")  # `jaxftc simulate` draws its plot with it
    from jaxftc.cli import main as jaxftc_main

    out = tmp_path / "tune"
    assert main(TINY + ["--grid", "0", "--out", str(out)]) == 0
    rc = jaxftc_main(
        ["simulate", "--config", str(out / "tuned.toml"), "--out", str(tmp_path / "sim")]
    )
    assert rc == 0 and Path(tmp_path / "sim" / "summary.json").exists()
