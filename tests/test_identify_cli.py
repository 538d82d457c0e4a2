"""jaxftc identify, run in-process: every bad record and bad fit setting refused with one line and
exit code 2 before anything is written; the EMPS walk-through end to end on a synthetic record of
known truth (the files, their contents, the identified scenario used by jaxftc simulate, the replay
of the record); an open-loop record; a validation record; an interrupted fit keeps the best
parameters so far."""

import contextlib
import io
import json
import math

import numpy as np
import pytest
import scipy.io

import identification
import jaxftc
from jaxftc import records
from jaxftc.cli import main

GTAU, KP, KV = 35.15, 160.18, 243.45  # the published EMPS drive gain and cascade gains
TRUTH = {
    "plant.mass": 100.0,
    "friction.viscous": 190.0,
    "friction.coulomb": 22.0,
    "friction.offset": -2.0,
}
"""The plant the synthetic records come from; the default scenario starts elsewhere (its plant
mass is 104.6, its friction EMPS's)."""
FAST = ["--starts", "1", "--max-steps", "8", "--bootstrap", "4", "--quiet"]


def _identify(capsys, *argv):
    """``jaxftc identify ARGV`` in-process: ``(exit code, stdout, stderr)``."""
    code = main(["identify", *map(str, argv)])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _one_line_error(err: str, *parts: str) -> str:
    """``err`` is exactly one ``jaxftc: error:`` line whose text after the ``'path': `` prefix of
    the file it names contains every part (a temporary file's name cannot satisfy them)."""
    assert err.endswith("\n") and err.count("\n") == 1, err
    assert err.startswith("jaxftc: error: "), err
    body = err[len("jaxftc: error: ") :].rstrip("\n")
    if body.startswith(("record '", "RECORD '")):
        body = body.split("': ", 1)[1]
    for part in parts:
        assert part in body, f"{part!r} not in {body!r}"
    return body


def _nothing_written(out):
    assert not out.exists() or not any(out.iterdir()), sorted(out.iterdir())


def _closed_loop_run(tmp_path, n=1000):
    """A short closed-loop record (t, y, u, r) saved as CSV: a sine tracked with reversals."""
    t = np.arange(n) * 1e-3
    r = 0.05 * np.sin(2 * np.pi * t)
    y = r + 1e-4 * np.cos(2 * np.pi * t)
    u = 300.0 * np.cos(2 * np.pi * t)
    path = tmp_path / "run.csv"
    records.save(records.from_arrays(t, y, u, r), path)
    return path


def _csv(path, times, outputs):
    path.write_text(
        "t,y,u,r\n" + "".join(f"{t},{y},1.0,0.0\n" for t, y in zip(times, outputs, strict=True))
    )
    return path


# -- 1. bad records: exit 2, one line naming the column and the sample (no fit runs) -------------


def _nan_output(tmp_path):
    path = _csv(tmp_path / "nan.csv", [0, 1e-3, 2e-3, 3e-3, 4e-3], [0, 0.1, 0.2, "nan", 0.3])
    return [path], ("output 'y'", "sample 3", "nan")


def _unequal_lengths(tmp_path):
    t = np.arange(50) * 1e-3
    path = tmp_path / "unequal.npz"
    np.savez(path, t=t, y=np.zeros(49), u=np.zeros(50), r=np.zeros(50))
    return [path], ("output 'y'", "49 samples", "time 't' has 50")


def _time_not_increasing(tmp_path):
    path = _csv(tmp_path / "back.csv", [0, 1e-3, 2e-3, 2e-3, 4e-3], [0] * 5)
    return [path], ("time 't'", "sample 3", "strictly increasing")


def _time_not_uniform(tmp_path):
    path = _csv(tmp_path / "jitter.csv", [0, 1e-3, 2e-3, 3.5e-3, 4.5e-3, 5.5e-3], [0] * 6)
    return [path], ("time 't'", "sample 3", "0.0015", "uniform")


def _missing_output_column(tmp_path):
    return [_closed_loop_run(tmp_path), "--output", "q"], ("no column output 'q'", "t, y, u, r")


def _empty_file(tmp_path):
    path = tmp_path / "empty.csv"
    path.write_text("")
    return [path], ("is empty",)


def _no_file(tmp_path):
    return [tmp_path / "absent.csv"], ("file not found",)


def _mat_without_qm(tmp_path):
    path = tmp_path / "DATA_EMPS.mat"
    column = np.zeros((20, 1))
    scipy.io.savemat(
        path,
        {"t": np.arange(20.0)[:, None] * 1e-3, "qg": column, "vir": column}
        | {"gtau": GTAU, "kp": KP, "kv": KV},
    )
    return [path], ("no EMPS variable 'qm'",)


@pytest.mark.parametrize(
    "bad",
    [
        _nan_output,
        _unequal_lengths,
        _time_not_increasing,
        _time_not_uniform,
        _missing_output_column,
        _empty_file,
        _no_file,
        _mat_without_qm,
    ],
)
def test_a_bad_record_is_one_line_naming_column_and_sample(tmp_path, capsys, bad):
    argv, parts = bad(tmp_path)
    out = tmp_path / "out"
    code, stdout, err = _identify(capsys, *argv, "--out", out, *FAST)
    assert code == 2
    assert stdout == ""
    _one_line_error(err, *parts)
    _nothing_written(out)


# -- 2. bad --params / --bound / fit settings: exit 2, one line naming the field and the value ---


@pytest.mark.parametrize(
    "options, parts",
    [
        (["--params", "plant.nope"], ["identify.params", "unknown parameter 'plant.nope'"]),
        (["--params", "filter.bandwidth"], ["'filter.bandwidth' cannot be identified"]),
        (["--params", "nominal.mass"], ["'nominal.mass' cannot be identified", "LQR design"]),
        (
            ["--params", "plant.mass,friction.static"],
            ["'friction.static' cannot be identified", "'coulomb_viscous'"],
        ),
        (["--params", "friction.smoothing"], ["'friction.smoothing' cannot be identified"]),
        (["--params", " , "], ["--params ' , '", "at least one"]),
        (["--bound", "plant.mass=200,100"], ["identify.bounds.plant.mass", "[200.0, 100.0]"]),
        (
            ["--params", "plant.mass", "--bound", "friction.coulomb=1,30"],
            ["identify.bounds.friction.coulomb = [1.0, 30.0]", "not a fitted", "plant.mass"],
        ),
        (["--bound", "plant.mass=1"], ["--bound 'plant.mass=1'", "NAME=LOW,HIGH"]),
        (["--bound", "plant.mass"], ["--bound 'plant.mass'", "NAME=LOW,HIGH"]),
        (["--bound", "plant.mass=a,b"], ["--bound 'plant.mass=a,b'", "NAME=LOW,HIGH"]),
        (["--bound", "plant.mass=0,200"], ["identify.bounds.plant.mass", "low must be > 0"]),
        (
            ["--method", "idim", "--plant", "cart_pole"],
            ["identify.method = 'idim'", "'cart_pole'"],
        ),
        (["--starts", "0"], ["identify.starts = 0", ">= 1"]),
        (["--smoothing", "0"], ["identify.smoothing = 0.0", "> 0"]),
    ],
    ids=lambda v: " ".join(v) if isinstance(v, list) and v[0].startswith("--") else None,
)
def test_a_bad_fit_setting_is_one_line_naming_field_and_value(tmp_path, capsys, options, parts):
    record = _closed_loop_run(tmp_path)
    out = tmp_path / "out"
    # --starts / --max-steps / --bootstrap come first: the options under test override them.
    code, stdout, err = _identify(capsys, record, *FAST, *options, "--out", out)
    assert code == 2
    assert stdout == ""
    _one_line_error(err, *parts)
    _nothing_written(out)


def test_the_record_of_the_refusals_resolves_the_default_parameters(tmp_path):
    """The refusals above come from the option under test: on their record, the default
    parameters resolve (the record itself is not what is refused)."""
    from tuning.parameters import resolve

    record = records.load(_closed_loop_run(tmp_path))
    scenario = jaxftc.default_scenario("linear_axis")
    fit = identification.fit_scenario(scenario, record, identification.DEFAULT_SMOOTHING)
    names = identification.default_params(scenario)
    assert set(resolve(fit, names, identify=True).names) == set(TRUTH)


# -- 3. the EMPS walk-through on a synthetic file (slow) -----------------------------------------


def _emps_scenario(**overrides):
    """The linear axis in the EMPS cascade (no feedforward, no compensation), the truth's plant."""
    return jaxftc.default_scenario("linear_axis").with_overrides(
        {
            "simulation.duration": 2.0,
            "compensator.kind": "none",
            "compensator.switch_on": 0.0,
            "initial.state": [0.0, 0.0],
            "reference.feedforward": False,
            "controller.gain": [GTAU * KV * KP, GTAU * KV],
            **TRUTH,
            **overrides,
        }
    )


def _save_emps(traj, path):
    """The published EMPS layout: (N, 1) columns and the three scalars."""

    def column(a):
        return np.asarray(a, np.float64).reshape(-1, 1)

    scipy.io.savemat(
        path,
        {
            "t": column(traj.time),
            "qm": column(traj.measured_state[:, 0]),
            "qg": column(traj.reference),
            "vir": column(traj.control / GTAU),
            "gtau": GTAU,
            "kp": KP,
            "kv": KV,
        },
    )
    return path


def _run_quietly(argv):
    """``main(argv)`` with stdout and stderr captured (for module-scoped fixtures)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(map(str, argv)))
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def emps(tmp_path_factory):
    """The documented command on a synthetic DATA_EMPS.mat, with a second record (another noise
    seed, another amplitude) as --validate and --json."""
    base = tmp_path_factory.mktemp("emps")
    traj, _ = jaxftc.simulate(_emps_scenario())
    data = _save_emps(traj, base / "DATA_EMPS.mat")
    other, _ = jaxftc.simulate(
        _emps_scenario(**{"simulation.seed": 1, "reference.amplitude": 0.08})
    )
    validation = _save_emps(other, base / "DATA_EMPS_VALIDATION.mat")
    out = base / "identified"
    argv = ["identify", data, "--plant", "linear_axis", "--out", out, "--validate", validation]
    code, stdout, err = _run_quietly([*argv, *FAST, "--json"])
    return {
        "code": code,
        "stdout": stdout,
        "stderr": err,
        "out": out,
        "data": data,
        "validation": validation,
        "json": json.loads((out / "identified.json").read_text()) if code == 0 else None,
        "base": base,
    }


@pytest.mark.slow
def test_emps_walkthrough_identifies_the_four_parameters(emps):
    assert emps["code"] == 0, emps["stderr"]
    ident = emps["json"]["identified"]
    params = ident["parameters"]
    assert list(params) == list(ident["settings"]["params"])
    assert set(params) == set(TRUTH)
    for name, entry in params.items():
        assert math.isfinite(entry["value"]), name
        assert entry["std_error"] > 0, name
        # the truth within 5 standard errors (each is known here; the start is not the truth)
        assert abs(entry["value"] - TRUTH[name]) < 5 * entry["std_error"], (name, entry)
    assert abs(params["plant.mass"]["value"] / TRUTH["plant.mass"] - 1) < 0.02
    corr = np.array(ident["correlation"]["matrix"], dtype=float)
    assert ident["correlation"]["names"] == list(params)
    assert corr.shape == (4, 4)
    np.testing.assert_allclose(corr, corr.T, atol=1e-12)
    np.testing.assert_allclose(np.diag(corr), 1.0, atol=1e-12)
    assert np.all(np.abs(corr) <= 1 + 1e-12)
    # the fit's error: small against the record's motion (0.1 m), at the measurement noise level
    assert 0 < ident["fit"]["rmse"] < 1e-4
    assert ident["settings"]["loop"].startswith("closed")
    assert ident["settings"]["samples"] == 2000
    assert ident["settings"]["record"] == str(emps["data"])
    record = emps["json"]
    assert {"python", "jax", "numpy"} <= set(record["versions"])
    assert isinstance(record["command"], str) and record["command"]


@pytest.mark.slow
def test_emps_json_prints_identified_json_on_stdout(emps):
    assert emps["code"] == 0, emps["stderr"]
    assert json.loads(emps["stdout"]) == emps["json"]


@pytest.mark.slow
def test_emps_identified_toml_is_the_identified_scenario_in_the_emps_loop(emps):
    params = emps["json"]["identified"]["parameters"]
    scenario = jaxftc.load_scenario(emps["out"] / "identified.toml")[0]
    mass = params["plant.mass"]["value"]
    assert scenario.plant.mass == pytest.approx(mass, rel=1e-12)
    assert scenario.nominal.mass == pytest.approx(mass, rel=1e-12)
    for key in ("coulomb", "viscous", "offset"):
        assert getattr(scenario.friction, key) == pytest.approx(
            params[f"friction.{key}"]["value"], rel=1e-12
        )
    # the loop is the one the file's gtau, kp, kv give (no --set named it): the default
    # scenario's feedforward is switched off
    np.testing.assert_allclose(scenario.controller.gain, [GTAU * KV * KP, GTAU * KV], rtol=1e-12)
    np.testing.assert_allclose(scenario.controller.max_input, GTAU * 10.0, rtol=1e-12)
    assert jaxftc.default_scenario("linear_axis").reference.feedforward is True
    assert scenario.reference.feedforward is False


@pytest.mark.slow
def test_emps_identified_toml_is_a_config_of_simulate(emps, capsys):
    out = emps["base"] / "simulated"
    config = emps["out"] / "identified.toml"
    argv = ["simulate", "--config", config, "--set", "simulation.duration=1"]
    code = main([*map(str, argv), "--set", "compensator.switch_on=0.5", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scenario"]["plant"]["mass"] == pytest.approx(
        emps["json"]["identified"]["parameters"]["plant.mass"]["value"], rel=1e-12
    )
    assert (out / "trajectory.npz").is_file()


def _replay_error(emps, overrides=None):
    """RMSE of jaxftc.simulate on replay.toml's scenario against the record's output, and the
    record's own tracking error (reference - output)."""
    scenario = jaxftc.load_scenario(emps["out"] / "replay.toml")[0]
    assert scenario.reference.kind == "recorded"
    assert scenario.record.file == str(emps["data"])
    record = records.load(emps["data"])
    traj, _ = jaxftc.simulate(scenario.with_overrides(overrides or {}))
    assert traj.output.shape == record.output.shape
    rmse = float(np.sqrt(np.mean((traj.output - record.output) ** 2)))
    tracking = float(np.sqrt(np.mean((record.reference - record.output) ** 2)))
    return rmse, tracking, record


@pytest.mark.slow
def test_emps_replay_follows_the_record(emps):
    rmse, tracking, _ = _replay_error(emps)
    fit_rmse = emps["json"]["identified"]["fit"]["rmse"]
    assert rmse < 5 * fit_rmse, (rmse, fit_rmse)


@pytest.mark.slow
def test_emps_replay_from_the_fits_initial_state_follows_the_record(emps):
    """replay.toml's loop (recorded reference, identified plant, scenario noise) started where
    the fit starts it follows the record to a few times the fit's error; the record's tracking
    error is far larger, so it follows the record, not only the reference."""
    record = records.load(emps["data"])
    start = {"initial.state": [float(record.output[0]), 0.0]}
    rmse, tracking, _ = _replay_error(emps, start)
    fit_rmse = emps["json"]["identified"]["fit"]["rmse"]
    assert rmse < 5 * fit_rmse, (rmse, fit_rmse)
    assert rmse < tracking / 10, (rmse, tracking)


@pytest.mark.slow
def test_emps_figures_are_written(emps):
    for name in ("output.png", "friction.png"):
        path = emps["out"] / name
        assert path.is_file() and path.stat().st_size > 10_000, name
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name


# -- 5. --validate ---------------------------------------------------------------------------


@pytest.mark.slow
def test_validate_reports_the_error_on_the_second_record(emps):
    ident = emps["json"]["identified"]
    validation = ident["validation"]
    assert validation["source"] == str(emps["validation"])
    # recomputed independently: the identified loop (replay.toml, noise free) on the second record
    scenario = jaxftc.load_scenario(emps["out"] / "replay.toml")[0]
    record = records.load(emps["validation"])
    replay = scenario.with_overrides(
        {
            "record.file": str(emps["validation"]),
            "noise.state_std": [0.0, 0.0],
            "initial.state": [float(record.output[0]), 0.0],
        }
    )
    traj, _ = jaxftc.simulate(replay)
    expected = float(np.sqrt(np.mean((traj.output - record.output) ** 2)))
    assert validation["rmse"] == pytest.approx(expected, rel=1e-6)
    assert validation["rmse"] != ident["fit"]["rmse"]  # another record, not the fitted one
    assert 0 < validation["rmse"] < 5 * ident["fit"]["rmse"]


# -- 4. an open-loop record (slow) -------------------------------------------------------------


@pytest.fixture(scope="module")
def open_loop_record(tmp_path_factory):
    """1 s of the linear axis driven by the recorded input only: t, y, u (no reference)."""
    scenario = _emps_scenario(**{"simulation.duration": 1.0})
    traj, _ = jaxftc.simulate(scenario)
    path = tmp_path_factory.mktemp("open") / "open.csv"
    records.save(records.from_arrays(traj.time, traj.measured_state[:, 0], traj.control), path)
    return path


@pytest.mark.slow
def test_an_open_loop_record_is_fitted_in_open_loop(open_loop_record, tmp_path, capsys):
    out = tmp_path / "out"
    code, _, err = _identify(capsys, open_loop_record, "--out", out, *FAST)
    assert code == 0, err
    ident = json.loads((out / "identified.json").read_text())["identified"]
    assert ident["settings"]["loop"].startswith("open")
    assert set(ident["parameters"]) == set(TRUTH)
    assert abs(ident["parameters"]["plant.mass"]["value"] / TRUTH["plant.mass"] - 1) < 0.05
    replay = jaxftc.load_scenario(out / "replay.toml")[0]
    assert replay.controller.input == "recorded"


# -- 6. an interrupted fit keeps the best parameters so far --------------------------------------


@pytest.mark.slow
def test_an_interrupted_fit_keeps_the_best_values_so_far(open_loop_record):
    calls = []

    def check_interrupt():
        calls.append(None)
        if len(calls) == 3:
            raise KeyboardInterrupt

    record = records.load(open_loop_record)
    # record.file named as the command names it: an open-loop fit refuses a scenario without one
    scenario = jaxftc.default_scenario("linear_axis").with_overrides(
        {"record.file": str(open_loop_record)}
    )
    result = identification.identify(
        record,
        scenario,
        ["plant.mass", "friction.viscous"],
        starts=1,
        max_steps=8,
        bootstrap=0,
        check_interrupt=check_interrupt,
    )
    assert len(calls) == 3  # no call after the interrupt
    assert result.fit.interrupted
    assert result.fit.iterations == 2
    assert np.all(np.isfinite(result.values)) and np.all(np.isfinite(result.std_errors))
    # the best so far: the two steps taken lowered the error from the scenario's start
    start_rmse = result.fit.history[0][1]
    assert result.fit.rmse < start_rmse
    assert result.to_json()["fit"]["interrupted"] is True
