"""The jaxftc console script: outputs, provenance, and exit code 2 on bad input."""

import json
import subprocess
import sys
import tomllib
from importlib import import_module

import numpy as np
import pytest

from jaxftc import cli
from jaxftc.scenario import Scenario

SHORT = ["--set", "simulation.duration=1.0", "--set", "compensator.switch_on=0.5"]


def test_scenario_command_prints_loadable_defaults(capsys):
    assert cli.main(["scenario"]) == 0
    text = capsys.readouterr().out
    from jaxftc.cli.commandline import tool_sections

    data = tomllib.loads(text)
    assert set(data) >= {"montecarlo", "tuning"}  # the tools' tables too
    for section in tool_sections():
        data.pop(section, None)
    assert Scenario.from_dict(data) == Scenario()


@pytest.mark.parametrize("plant", ["cart_pole", "two_mass", "linear_axis"])
def test_every_command_reads_what_scenario_prints(plant, tmp_path, capsys):
    """``jaxftc scenario --plant P`` prints every table a command accepts (jaxftc's, then the
    tools' with a comment naming their readers), and every command reads the file back to its
    defaults: each gets past the whole validation and stops at ``--out`` (an existing file),
    the last check before anything is built."""
    from jaxftc.cli.commandline import tool_entries, tool_sections
    from jaxftc.scenario import default, load
    from montecarlo.config import from_tables, same
    from tuning.config import TuningConfig

    assert cli.main(["scenario", "--plant", plant]) == 0
    text = capsys.readouterr().out
    lines = text.splitlines()
    for section, owner, reader in (("montecarlo", "montecarlo", "tune"), ("tuning", "tune", "")):
        at = lines.index(f"[{section}]")
        comment = next(ln for ln in lines[at - 2 : at] if ln.startswith(f"# [{section}]: read"))
        assert comment.startswith(f"# [{section}]: read by jaxftc {owner}"), comment
        assert f"jaxftc {reader}" in comment and comment.endswith("(the other commands ignore it)")
    assert lines.index("[metrics]") < lines.index("[montecarlo]") < lines.index("[tuning]")
    config = tmp_path / "all.toml"
    config.write_text(text)
    scenario, extras = load(config, (), tool_sections())
    assert scenario == default(plant)
    assert same(from_tables(scenario, extras["montecarlo"]), from_tables(default(plant), {}))
    assert TuningConfig.from_table(extras["tuning"]) == TuningConfig()
    afile = tmp_path / "afile"
    afile.write_text("")
    tools = [name for name, _ in tool_entries(warn=False)]
    assert {"montecarlo", "tune"} <= set(tools)
    for command in ("simulate", "reproduce", *tools):
        assert cli.main([command, "--config", str(config), "--out", str(afile)]) == 2, command
        err = capsys.readouterr().err
        assert err == f"jaxftc: error: --out {str(afile)!r}: is an existing file, not a " + (
            "directory\n"
        ), (command, err)


def test_simulate_writes_trajectory_summary_and_plot(tmp_path, capsys):
    out = tmp_path / "sim"
    config = tmp_path / "all.toml"  # one file for every command: tool sections are ignored
    config.write_text("[simulation]\nseed = 4\n[montecarlo]\nruns = 3\n[tuning]\nsteps = 2\n")
    argv = ["simulate", "--config", str(config), *SHORT, "--out", str(out), "--json"]
    assert cli.main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["seed"] == 4
    assert summary["scenario"]["simulation"]["duration"] == 1.0
    assert summary["versions"]["jax"] and summary["versions"]["jaxftc"]
    assert set(summary["metrics"]) >= {
        "tracking_rmse",
        "friction_estimate_rmse",
        "max_abs_excursion",
        "control_effort",
    }
    data = np.load(out / "trajectory.npz")
    assert data["state"].shape == (1000, 4)
    np.testing.assert_allclose(
        summary["metrics"]["max_abs_excursion"], np.max(np.abs(data["state"][500:, 2])), rtol=1e-12
    )
    assert (out / "trajectory.png").stat().st_size > 10_000
    assert json.loads((out / "summary.json").read_text()) == summary


@pytest.mark.parametrize(
    "override, field",
    [
        ("plant.cart_mass=-1", "plant.cart_mass"),
        ("noise.state_std=[0,-0.1,0,0]", "noise.state_std[1]"),
        ("filter.bandwith=3", "filter.bandwith"),
        ("filter.bandwidth=[1]", "filter.bandwidth"),
        ("disturbance.std=nan", "disturbance.std"),
        ("simulation.sample_time=50", "simulation.sample_time"),
    ],
)
def test_bad_input_exits_2_before_compiling(override, field, tmp_path, capsys, monkeypatch):
    def no_build(*a, **k):
        raise AssertionError("build() reached with invalid input")

    monkeypatch.setattr(import_module("jaxftc.rollout"), "build", no_build)
    out = tmp_path / "never"
    assert cli.main(["simulate", "--set", override, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("jaxftc: error: ") and field in err[0]
    assert not out.exists()


def test_console_script_bad_input_has_no_traceback():
    proc = subprocess.run(
        [sys.executable, "-m", "jaxftc", "simulate", "--set", "plant.pole_length=0"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert lines[-1] == "jaxftc: error: plant.pole_length = 0.0: must be > 0"
    assert "Traceback" not in proc.stderr
    proc = subprocess.run(
        [sys.executable, "-m", "jaxftc", "simulate", "--bogus"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr


@pytest.mark.slow
def test_reproduce_small(tmp_path, capsys):
    out = tmp_path / "rep"
    args = [
        "reproduce",
        "--set",
        "simulation.duration=4.0",
        "--set",
        "compensator.switch_on=2.0",
        "--set",
        "reference.period=2.0",
        "--seeds",
        "2",
        "--out",
        str(out),
        "--json",
    ]
    assert cli.main(args) == 0
    result = json.loads(capsys.readouterr().out)
    assert [r["compensator"] for r in result["table"]] == ["none", "nlga", "model", "oracle"]
    for name in (
        "fig3_friction_models",
        "fig4_friction_estimates",
        "fig5_tracking",
        "fig6_tracking_zoom",
    ):
        assert (out / f"{name}.png").stat().st_size > 10_000
    assert "| compensator |" in (out / "metrics.md").read_text()
    # the uncompensated part is common to every loop (same noise, same plant)
    before = {r["tracking_rmse_before"] for r in result["table"]}
    assert len(before) == 1
