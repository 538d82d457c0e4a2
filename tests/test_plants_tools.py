"""`jaxftc montecarlo` and `jaxftc tune` end to end on the two new shipped plants (small sizes),
with the plant chosen by `--set plant.kind=NAME` and nothing plant-specific in the tools."""

import json

import numpy as np
import pytest

import jaxftc
from jaxftc.distribution import parameters
from montecarlo import cli as mc_cli
from montecarlo import report
from tuning.cli import main as tune_main

NEW = ("two_mass", "linear_axis")


@pytest.mark.slow
@pytest.mark.parametrize("name", NEW)
def test_monte_carlo_on_the_plant(name, tmp_path, capsys):
    out = tmp_path / "mc"
    argv = ["--set", f"plant.kind={name}", "--set", "montecarlo.duration=1.0"]
    argv += ["--set", "montecarlo.envelope_runs=2", "--runs", "4", "--chunk-size", "2"]
    assert mc_cli.main(argv + ["--no-progress", "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["runs"] == 4
    assert {c["failure_rate"] for c in summary["compensators"].values()} == {0.0}
    cols = report.read_csv(out / "runs.csv")
    plant = jaxftc.plants.get(name)
    sampled = [k for k, v in plant.default_distribution().items() if v["family"] == "uniform"]
    for key in sampled:  # every default draw is a column, inside its support
        entry = plant.default_distribution()[key]
        assert np.all((cols[key] >= entry["low"]) & (cols[key] <= entry["high"])), key
    assert set(sampled) <= set(parameters(name))
    for png in ("ecdf_tracking_rmse.png", "friction_error_envelope.png"):
        assert (out / png).stat().st_size > 0


@pytest.mark.slow
@pytest.mark.parametrize("name", NEW)
def test_tuning_on_the_plant(name, tmp_path, capsys):
    out = tmp_path / "tune"
    argv = ["--set", f"plant.kind={name}", "--set", "montecarlo.duration=1.0"]
    argv += ["--batch", "2", "--heldout-batch", "2", "--steps", "2", "--grid", "2"]
    assert tune_main(argv + ["--out", str(out), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert set(result["tuned"]) == {"filter.forgetting_factor", "filter.bandwidth"}
    assert result["scenario"]["plant"]["kind"] == name
    tuned, _ = jaxftc.load_scenario(out / "tuned.toml")
    assert tuned.plant.kind == name
    assert tuned.filter.forgetting_factor == result["tuned"]["filter.forgetting_factor"]
