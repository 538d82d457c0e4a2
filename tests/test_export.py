"""jaxftc export: the C generated from each estimator's JAX code reproduces jaxftc's trace on a
recorded closed-loop channel (compiled with the system C compiler, zero warnings), the
plant's channel functions reproduce jaxftc's, the python-control systems reproduce the linear
estimators and the LQR loop, and bad requests are one line with exit code 2."""

from __future__ import annotations

import math
import re
import shutil
import subprocess
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxftc
from jaxftc import cli, export, lqr
from jaxftc.scenario import default

# Whole commands, subprocesses or compiles of several programs: deselected by the quick tier
# (pytest -m "not slow"); the full suite, and CI, run them.
pytestmark = pytest.mark.slow

CC = shutil.which("cc")
CFLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2"]
KINDS = ("nlga", "model", "eso", "dob", "kalman", "super_twisting")
PLANT = "cart_pole"


def needs_cc():
    if CC is None:
        pytest.skip("no C compiler (cc) on PATH: the generated C code is not compiled here")


@pytest.fixture(scope="module")
def loop():
    return jaxftc.build(default(PLANT), jnp.float64)


@pytest.fixture(scope="module")
def record(loop):
    """One 20 s closed-loop run (the NLGA filter compensating): the recorded channel every
    estimator is checked on."""
    return export.golden(loop, "nlga")


def _golden_for(loop, record, kind):
    model = export.EstimatorModel.from_loop(loop, kind)
    trace = export.estimator_trace(
        model, record.measured_state, record.output, record.m1, record.m2
    )
    return model, export.Golden(
        record.time,
        record.measured_state,
        record.control,
        record.output,
        record.m1,
        record.m2,
        trace,
        record.loop_estimate,
    )


def _compile_and_run(tmp_path, loop, record, kind, dtype) -> dict:
    model, golden = _golden_for(loop, record, kind)
    generated = export.estimator_files(model, dtype)
    files = dict(generated.files)
    files.update(export.channel_files(loop.config.plant, loop.params.nominal, dtype))
    files[f"test_{kind}.c"] = export.test_program(
        kind, loop.config.plant, generated.estimate_reads, dtype
    )
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    (tmp_path / "golden.csv").write_text(golden.csv(loop.config.plant.state_names))
    sources = [n for n in files if n.endswith(".c")]
    build = subprocess.run(
        [CC, *CFLAGS, *sources, "-lm", "-o", "check"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert build.returncode == 0 and not build.stderr, build.stderr  # zero warnings
    run = subprocess.run(
        ["./check", "golden.csv"], cwd=tmp_path, capture_output=True, text=True, timeout=60
    )
    assert run.returncode == 0, run.stderr
    out = {}
    for line in run.stdout.splitlines():
        m = re.match(r"(\S+) max_abs_error (\S+) peak (\S+) relative (\S+)", line)
        if m:
            out[m[1]] = float(m[4])
        elif line.startswith("samples"):
            out["samples"] = int(line.split()[1])
    return out


def test_the_recorded_trace_is_the_closed_loops(record):
    """The golden trace (the estimator run on the channel recomputed from the record) is the
    estimate the closed loop applied: the CSV's channel is what the loop fed its estimator."""
    peak = np.max(np.abs(record.loop_estimate))
    assert peak > 0.1
    assert np.max(np.abs(record.estimate - record.loop_estimate)) <= 1e-12 * peak
    assert len(record.time) == 20_000  # 20 s at 1 ms


@pytest.mark.parametrize("kind", KINDS)
def test_generated_c_reproduces_jaxftc(kind, loop, record, tmp_path):
    """float64 C within 1e-12 of jaxftc's trace relative to its peak; float32 C within 1e-5 of
    the float64 trace over the 20 s record; the channel functions (float64) within 1e-12."""
    needs_cc()
    (tmp_path / "f64").mkdir()
    (tmp_path / "f32").mkdir()
    double = _compile_and_run(tmp_path / "f64", loop, record, kind, "float64")
    single = _compile_and_run(tmp_path / "f32", loop, record, kind, "float32")
    assert double["samples"] == single["samples"] == len(record.time)
    assert double["F_hat"] <= 1e-12, double
    assert single["F_hat"] <= 1e-5, single
    for name in ("y", "m1", "m2"):
        assert double[name] <= 1e-12, (name, double)


@pytest.mark.parametrize("plant", ["two_mass", "linear_axis"])
def test_channel_functions_of_the_other_shipped_plants(plant, tmp_path):
    """y, M1, M2 in C from measured states and inputs equal jaxftc's plant_output on them."""
    needs_cc()
    loop = jaxftc.build(default(plant), jnp.float64)
    n = loop.config.plant.n_states
    rng = np.random.default_rng(1)
    scale = np.asarray(loop.config.plant.state_scale(), np.float64)
    xs = rng.normal(size=(200, n)) * scale
    us = rng.normal(size=200) * 10.0
    y, m1, m2 = export.channel_trace(loop, xs, us)
    files = export.channel_files(loop.config.plant, loop.params.nominal)
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    prefix = f"jaxftc_{plant}"
    rows = "\n".join(
        "{" + ", ".join(repr(float(v)) for v in (*x, u)) + "}," for x, u in zip(xs, us, strict=True)
    )
    (tmp_path / "main.c").write_text(
        f'#include <stdio.h>\n#include "{prefix}_channel.h"\n'
        f"static const double rows[][{n + 1}] = {{\n{rows}\n}};\n"
        "int main(void)\n{\n"
        f"    static const {prefix}_model M = {prefix.upper()}_MODEL;\n"
        "    size_t i;\n"
        "    for (i = 0; i < sizeof rows / sizeof rows[0]; ++i)\n"
        f'        printf("%.17g %.17g %.17g\\n", {prefix}_output(&M, rows[i]), '
        f"{prefix}_m1(&M, rows[i]), {prefix}_m2(&M, rows[i], rows[i][{n}]));\n"
        "    return 0;\n}\n"
    )
    build = subprocess.run(
        [CC, *CFLAGS, "main.c", f"{prefix}_channel.c", "-lm", "-o", "check"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert build.returncode == 0 and not build.stderr, build.stderr
    out = subprocess.run(["./check"], cwd=tmp_path, capture_output=True, text=True, check=True)
    got = np.array([[float(v) for v in line.split()] for line in out.stdout.splitlines()])
    for j, ref in enumerate((y, m1, m2)):
        assert np.max(np.abs(got[:, j] - ref)) <= 1e-12 * np.max(np.abs(ref)), j


def test_the_generated_estimator_needs_only_math_h_and_no_state_outside(loop):
    for kind in KINDS:
        files = export.estimator_files(export.EstimatorModel.from_loop(loop, kind)).files
        source, header = files[f"jaxftc_{kind}.c"], files[f"jaxftc_{kind}.h"]
        includes = re.findall(r"#include\s+(\S+)", source + header)
        assert set(includes) == {f'"jaxftc_{kind}.h"', "<math.h>"}, includes
        for word in ("malloc", "static", "extern"):
            assert word not in source, (kind, word)
        for function in ("init", "estimate", "update"):
            assert f"jaxftc_{kind}_{function}(" in header


def test_the_c_follows_the_estimators_code(loop):
    """The generator reads the estimator's definition: another gain changes the coefficients
    in the struct, and the update's statements are the traced primitives (the ESO's division
    by the held M1, its exp-free update)."""
    changed = loop.replace(
        estimators={
            **loop.params.estimators,
            "eso": loop.params.estimators["eso"]._replace(
                observer_bandwidth=jnp.asarray(30.0, jnp.float64)
            ),
        }
    )
    a = export.estimator_files(export.EstimatorModel.from_loop(loop, "eso")).files
    b = export.estimator_files(export.EstimatorModel.from_loop(changed, "eso")).files
    assert a["jaxftc_eso.c"] == b["jaxftc_eso.c"]  # same code
    assert a["jaxftc_eso.h"] != b["jaxftc_eso.h"]  # other constants
    assert repr(math.exp(-30.0 * 1e-3)) in b["jaxftc_eso.h"]
    assert "p->fault_gain / s->last_m1" in a["jaxftc_eso.c"]


class _ErfParams(NamedTuple):
    gain: jax.Array


class _ErfState(NamedTuple):
    value: jax.Array


def test_an_unsupported_primitive_is_named(loop):
    import dataclasses

    from jaxftc.estimators import Estimator, Gain

    @dataclasses.dataclass(frozen=True)
    class Sorting(Estimator):
        name: ClassVar = "test_export_sorting"
        gains: ClassVar = (Gain("gain", 1.0, "", "g"),)
        Params: ClassVar = _ErfParams

        def init(self, params, coeffs):
            return _ErfState(jnp.zeros(()))

        def update(self, state, output, m1, m2, coeffs):
            return _ErfState(jnp.cumsum(jnp.stack([output, m1]))[1])

        def friction_estimate(self, state):
            return -state.value

    zero = jnp.zeros((), jnp.float64)
    model = export.EstimatorModel(
        Sorting(), loop.config.plant, _ErfParams(zero), (), _ErfState(zero), 1e-3
    )
    with pytest.raises(export.UnsupportedPrimitive, match="'cumsum'"):
        export.estimator_files(model)


@pytest.mark.parametrize("kind", export.LINEAR)
def test_statespace_forced_response_is_the_estimator(kind, loop, record):
    """control.forced_response of the exported system on the recorded channel equals jaxftc's
    estimator on it to 1e-10 (from the first sample on; the Kalman filter from its
    steady-state covariance)."""
    import control

    sys = export.statespace(loop, kind)
    assert sys.dt == pytest.approx(1e-3) and sys.ninputs == 2 and sys.noutputs == 1
    model = export.EstimatorModel.from_loop(loop, kind)
    e, c = model.estimator, model.coefficients
    m1 = float(record.m1[0])
    assert np.all(record.m1 == m1)  # the cart-pole's M1 is constant
    y, m2 = record.output, record.m2
    s1 = e.update(model.state0, y[0], m1, m2[0], c)
    steady = export.steady_state(loop, kind)
    frozen = {n: getattr(steady, n) for n in s1._fields if n not in sys.state_labels}
    s1 = s1._replace(**frozen)

    def step(s, inputs):
        return e.update(s, inputs[0], m1, inputs[1], c), e.friction_estimate(s)

    _, reference = jax.lax.scan(step, s1, (jnp.asarray(y[1:]), jnp.asarray(m2[1:])))
    x0 = [float(getattr(s1, n)) for n in sys.state_labels]
    response = control.forced_response(sys, U=np.stack([y[1:], m2[1:]]), X0=x0)
    got = np.asarray(response.outputs).reshape(-1)
    reference = np.asarray(reference)
    assert np.max(np.abs(got - reference)) <= 1e-10 * np.max(np.abs(reference))


@pytest.mark.parametrize("kind", ["nlga", "super_twisting", "model"])
def test_statespace_refuses_a_nonlinear_estimator(kind, loop):
    with pytest.raises(export.NonlinearEstimator, match=f"estimator '{kind}': not linear"):
        export.statespace(loop, kind)


def test_the_linearity_check_catches_the_sliding_mode(loop):
    """Without the name list, the numerical check itself refuses the super-twisting observer
    (its update is sign and square-root of the output error)."""
    from jaxftc.export.linear import _statespace

    with pytest.raises(export.NonlinearEstimator, match="misses by"):
        _statespace(loop, "super_twisting", None)


def test_closed_loop_poles_are_the_lqr_eigenvalues(loop):
    s = default(PLANT)
    nominal = tuple(float(getattr(s.nominal, k)) for k in loop.config.plant.parameter_names)
    _, poles = lqr.gain(
        loop.config.plant, nominal, s.controller.state_weight, s.controller.input_weight
    )
    got = np.sort_complex(export.closed_loop(loop).poles())
    want = np.sort_complex(poles)
    assert np.max(np.abs(got - want)) <= 1e-10 * np.max(np.abs(want))
    lg = export.loop_gain(loop)
    import control

    closed = control.feedback(lg, 1)  # K x with u = -K x: the same characteristic polynomial
    assert np.max(np.abs(np.sort_complex(closed.poles()) - want)) <= 1e-8 * np.max(np.abs(want))


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--estimator", "oracle"], "--estimator 'oracle': the true friction"),
        (["--estimator", "none"], "--estimator 'none': no compensation"),
        (["--estimator", "wobble"], "--estimator 'wobble': unknown (exportable: nlga"),
        (["--estimator", "nlga", "--format", "control"], "--estimator 'nlga': not linear"),
        (
            ["--estimator", "super_twisting", "--format", "control"],
            "--estimator 'super_twisting': not linear",
        ),
        (["--estimator", "eso", "--format", "matlab"], "argument --format: invalid choice"),
        (["--estimator", "eso", "--dtype", "float16"], "argument --dtype: invalid choice"),
    ],
)
def test_bad_requests_are_one_line_and_exit_2(argv, message, tmp_path, capsys):
    try:
        code = cli.main(["export", *argv, "--out", str(tmp_path / "o")])
    except SystemExit as e:  # the parser's own refusal (an invalid choice)
        code = e.code
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and message in err[0], err
    assert not (tmp_path / "o").exists()


def test_an_estimator_the_plant_cannot_use_is_refused(tmp_path, capsys):
    """A plant whose M1 changes sign: eso (which divides by M1) is refused in one line."""
    from test_compare import Crank

    from jaxftc import plants

    plants.register(Crank())
    config = tmp_path / "crank.toml"
    config.write_text('[plant]\nkind = "test_crank"\n')
    code = cli.main(
        ["export", "--config", str(config), "--estimator", "eso", "--out", str(tmp_path / "o")]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert err[0].startswith("jaxftc: error: --estimator 'eso' divides by M1, which changes sign")
    assert "on plant 'test_crank'" in err[0]


def test_export_command_writes_c_and_control(tmp_path, capsys):
    needs_cc()
    out = tmp_path / "c"
    assert cli.main(["export", "--estimator", "dob", "--dtype", "float32", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "dob (float32) for cart_pole" in err
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(
        [
            "golden.csv",
            "jaxftc_cart_pole_channel.c",
            "jaxftc_cart_pole_channel.h",
            "jaxftc_dob.c",
            "jaxftc_dob.h",
            "test_dob.c",
        ]
    )
    build = subprocess.run(
        [CC, *CFLAGS, "test_dob.c", "jaxftc_dob.c", "jaxftc_cart_pole_channel.c", "-lm"],
        cwd=out,
        capture_output=True,
        text=True,
    )
    assert build.returncode == 0 and not build.stderr, build.stderr
    run = subprocess.run(["./a.out"], cwd=out, capture_output=True, text=True, check=True)
    relative = float(re.search(r"F_hat .* relative (\S+)", run.stdout)[1])
    assert relative <= 1e-5

    out = tmp_path / "control"
    assert cli.main(["export", "--estimator", "eso", "--format", "control", "--out", str(out)]) == 0
    data = np.load(out / "eso.npz")
    assert list(data["inputs"]) == ["y", "M2"] and list(data["outputs"]) == ["F_hat"]
    assert float(data["dt"]) == pytest.approx(1e-3)
    loop = jaxftc.build(default(PLANT), jnp.float64)
    np.testing.assert_array_equal(data["A"], export.statespace(loop, "eso").A)
    closed = np.load(out / "closed_loop.npz")
    assert float(closed["dt"]) == 0.0 and closed["A"].shape == (4, 4)


def test_compensated_loop_separates_on_a_linear_plant():
    """On the linear axis (linear plant and channel) the sampled compensated loop's poles are
    the sampled LQR loop's and the estimator's own (separation), which python-control computes
    independently of the interconnection."""
    import control

    loop = jaxftc.build(default("linear_axis"), jnp.float64)
    base = control.feedback(control.sample_system(export.loop_gain(loop), 1e-3), 1)
    for kind in export.LINEAR:
        closed = control.feedback(export.compensated_loop_gain(loop, kind, "nominal"), 1)
        want = np.concatenate([base.poles(), export.statespace(loop, kind).poles()])
        got = closed.poles()
        assert len(got) == len(want)
        for p in want:  # each expected pole has a match (double poles split by rounding)
            assert np.min(np.abs(got - p)) <= 1e-6, (kind, p, got)
        assert np.max(np.abs(got)) < 1


def test_margins_of_the_lqr_loop_and_of_the_compensated_nominal_loop(loop):
    """The LQR return difference |1 + L(jw)| >= 1 (so a phase margin >= 60 deg), read off the
    frequency response; on the nominal model a channel estimator sees no fault and leaves the
    sampled loop's margins as they were (to the sampling's O(T))."""
    import control

    lqr_margins = export.margins(export.loop_gain(loop))
    assert lqr_margins.stability_margin >= 1 - 1e-6 and lqr_margins.phase_margin >= 60
    sampled = export.margins(control.sample_system(export.loop_gain(loop), 1e-3), points=4000)
    for kind in export.LINEAR:
        m = export.margins(export.compensated_loop_gain(loop, kind, "nominal"), points=4000)
        assert abs(m.phase_margin - sampled.phase_margin) < 0.5, (kind, m, sampled)
        assert abs(m.stability_margin - sampled.stability_margin) < 0.01, (kind, m, sampled)


def test_the_steady_kalman_system_is_the_riccati_filter(loop):
    """The Kalman filter's exported system is the textbook steady-state predictor built from
    SciPy's discrete Riccati solution for its model ([[1, T M1], [0, 1]], z = y, process noise
    diag(q_y T, q_f T), measurement noise r): A = F (I - K H), B = [F K, (T, 0)]."""
    import scipy.linalg

    sys = export.statespace(loop, "kalman")
    assert list(sys.state_labels) == ["output_estimate", "fault_estimate"]
    p = loop.params.estimators["kalman"]
    t, m1 = 1e-3, export.linear.channel_m1(loop)
    f = np.array([[1.0, t * m1], [0.0, 1.0]])
    h = np.array([[1.0, 0.0]])
    q = np.diag([float(p.output_intensity) * t, float(p.friction_intensity) * t])
    r = np.array([[float(p.output_noise)]])
    prior = scipy.linalg.solve_discrete_are(f.T, h.T, q, r)
    gain = prior @ h.T / (h @ prior @ h.T + r)
    a = f @ (np.eye(2) - gain @ h)
    b = np.hstack([f @ gain, [[t], [0.0]]])
    np.testing.assert_allclose(sys.A, a, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(sys.B, b, rtol=1e-7, atol=1e-12)
    np.testing.assert_array_equal(sys.C, [[0.0, -1.0]])
