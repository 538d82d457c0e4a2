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


def test_tuned_toml_runs_in_jaxftc_simulate(tmp_path):
    pytest.importorskip("jaxftc.plots")  # `jaxftc simulate` draws its plot with it
    from jaxftc.cli import main as jaxftc_main

    out = tmp_path / "tune"
    assert main(TINY + ["--grid", "0", "--out", str(out)]) == 0
    rc = jaxftc_main(
        ["simulate", "--config", str(out / "tuned.toml"), "--out", str(tmp_path / "sim")]
    )
    assert rc == 0 and Path(tmp_path / "sim" / "summary.json").exists()
