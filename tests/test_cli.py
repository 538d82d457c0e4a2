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


def _options(parser, path):
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _options(sub, (*path, name))
        elif action.help != argparse.SUPPRESS:
            yield " ".join(path), action


def test_every_option_of_every_command_has_a_help_line_with_its_default():
    import argparse

    from jaxftc.cli import build_parser

    flags = (argparse._StoreTrueAction, argparse._HelpAction, argparse._VersionAction)
    seen = 0
    for command, action in _options(build_parser(), ("jaxftc",)):
        seen += 1
        name = "/".join(action.option_strings) or action.dest
        assert action.help and action.help.strip(), f"{command} {name}: no help"
        if action.option_strings and not isinstance(action, flags):
            # The formatter appends a default that is not None; a None default is explained.
            assert action.default is not None or "default" in action.help, (
                f"{command} {name}: help does not say its default"
            )
    assert seen > 40  # every subcommand's options were visited


def test_command_help_speaks_to_users_not_of_internals():
    import argparse

    from jaxftc.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, command in sub.choices.items():
        text = command.format_help()
        for internal in ("sched_setaffinity", "thread pool", "XLA"):
            assert internal not in text, f"jaxftc {name} --help explains {internal!r}"


def test_the_simulate_figure_shows_the_tracking_error_on_its_own_scale():
    """On the linear axis the error (about 1e-5 m) is invisible beside a 0.1 m reference: the
    figure has a panel of it, scaled to it, and the applied estimate beside the true friction."""
    import jax
    import numpy as np

    import jaxftc
    from jaxftc.cli import plots

    s = jaxftc.default_scenario("linear_axis").with_overrides(
        {"simulation.duration": 2.0, "compensator.switch_on": 0.5, "compensator.kind": "eso"}
    )
    traj, _ = jaxftc.simulate(s, key=jax.random.key(0))
    fig = plots.trajectory_figure(traj, s)
    axes = {ax.get_ylabel().split(" [")[0]: ax for ax in fig.axes}
    error = np.asarray(traj.output) - np.asarray(traj.reference)
    panel = axes["tracking error"]
    shown = panel.lines[0].get_ydata()
    np.testing.assert_array_equal(shown, error)
    low, high = panel.get_ylim()
    assert high - low < 10 * np.ptp(error)  # scaled to the error, not to the reference
    labels = [line.get_label() for line in axes["friction"].lines]
    assert "true friction" in labels and "eso estimate" in labels
    applied = next(x for x in axes["friction"].lines if x.get_label() == "eso estimate")
    np.testing.assert_array_equal(applied.get_ydata(), np.asarray(traj.estimate))
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_outputs_record_the_command_as_it_is_typed(tmp_path):
    """The record's ``command`` is what a user types: the console script's name, not where it
    is installed; ``python -m module`` for a module; a script by the name it was given. Each
    form is run for real (the interpreter's own argv, not a made-up one)."""
    show = "from jaxftc.cli.provenance import command_line; print(command_line())"
    (tmp_path / "tool").mkdir()
    (tmp_path / "tool" / "__main__.py").write_text(show)
    (tmp_path / "script.py").write_text(show)
    console = tmp_path / "bin" / "jaxftc-like"
    console.parent.mkdir()
    console.write_text(f"#!{sys.executable}\n{show}\n")  # as pip writes a console script
    console.chmod(0o755)
    forms = {
        "python -m tool --out 'a b'": [sys.executable, "-m", "tool", "--out", "a b"],
        "python script.py --runs 8": [sys.executable, "script.py", "--runs", "8"],
        "jaxftc-like compare --out o": [str(console), "compare", "--out", "o"],
    }
    for typed, argv in forms.items():
        done = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        assert done.stdout.strip() == typed
