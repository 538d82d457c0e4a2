"""IDIM-LS (identification.idim): the least-squares algebra against closed forms and a Monte
Carlo, recovery of the EMPS parameters from a noise-free synthetic run, the errors-in-variables
bias under position noise, and the refusals of bad settings."""

import types

import numpy as np
import pytest
import scipy.linalg
import scipy.signal

from identification.idim import idim, least_squares, settling_samples
from jaxftc.fields import ScenarioError

# The EMPS reference model (Janot, Gautier, Brunot 2019): M, Fv, Fc, offset.
EMPS = {
    "plant.mass": 95.1089,
    "friction.viscous": 203.5034,
    "friction.coulomb": 20.3935,
    "friction.offset": -3.1648,
}
SAMPLE_TIME = 1e-3
DURATION = 25.0
SINES = ((0.06, 0.2, 0.0), (0.04, 0.5, 1.0))
"""(amplitude m, frequency Hz, phase rad): |q| <= 0.1 m, |q'| <= 0.2 m/s, |q''| <= 0.49 m/s^2."""


def motion(t):
    """The exact position, velocity and acceleration of the sum of sines."""
    q = v = a = 0.0
    for amplitude, frequency, phase in SINES:
        w = 2 * np.pi * frequency
        q = q + amplitude * np.sin(w * t + phase)
        v = v + amplitude * w * np.cos(w * t + phase)
        a = a - amplitude * w**2 * np.sin(w * t + phase)
    return q, v, a


def emps_force(v, a):
    p = EMPS
    return (
        p["plant.mass"] * a
        + p["friction.viscous"] * v
        + p["friction.coulomb"] * np.sign(v)
        + p["friction.offset"]
    )


def record(position, force, sample_time=SAMPLE_TIME):
    n = len(position)
    return types.SimpleNamespace(
        time=np.arange(n) * sample_time,
        output=np.asarray(position, dtype=float),
        input=None if force is None else np.asarray(force, dtype=float),
        reference=np.zeros(n),
        sample_time=sample_time,
    )


def emps_record(noise=0.0, seed=0):
    t = np.arange(round(DURATION / SAMPLE_TIME)) * SAMPLE_TIME
    q, v, a = motion(t)
    q = q + noise * np.random.default_rng(seed).standard_normal(t.size)
    return record(q, emps_force(v, a))


def relative_errors(result):
    return {name: result.value(name) / EMPS[name] - 1.0 for name in result.names}


# -- least squares ---------------------------------------------------------------------------


def test_values_and_standard_errors_are_the_closed_form():
    result = idim(emps_record(noise=1e-6))
    w, f = result.regressors, result.force
    assert w.shape == (result.n_samples, 4) and f.shape == (result.n_samples,)
    normal = np.linalg.solve(w.T @ w, w.T @ f)
    np.testing.assert_allclose(result.values, normal, rtol=1e-10)
    np.testing.assert_allclose(result.values, scipy.linalg.lstsq(w, f)[0], rtol=1e-10)

    r = f - w @ normal
    m, p = w.shape
    covariance = (r @ r) / (m - p) * np.linalg.inv(w.T @ w)
    std = np.sqrt(np.diag(covariance))
    np.testing.assert_allclose(result.std_errors, std, rtol=1e-8)
    np.testing.assert_allclose(result.correlation, covariance / np.outer(std, std), atol=1e-8)
    np.testing.assert_allclose(np.diag(result.correlation), 1.0, rtol=1e-12)
    assert result.residual_rms == pytest.approx(np.sqrt(np.mean(r**2)), rel=1e-8)
    assert result.relative_error == pytest.approx(
        100 * np.linalg.norm(r) / np.linalg.norm(f), rel=1e-8
    )


def test_rows_used_are_the_margins_and_the_decimation():
    rec = emps_record()
    n = rec.output.size
    result = idim(rec, margin=123, decimate=7)
    assert result.n_samples == len(range(123, n - 123, 7))
    assert result.settings["margin"] == 123 and result.settings["decimate"] == 7
    # The default margin: five settling times of the low-pass.
    default = idim(rec)
    assert default.settings["margin"] == 5 * settling_samples(4, 100.0, SAMPLE_TIME)


def test_settling_samples_is_the_butterworth_step_response_settling():
    # At 10 Hz and 1 kHz the digital filter is the analog one (the bilinear warping is 0.3 %).
    order, cutoff = 4, 10.0
    b, a = scipy.signal.butter(order, 2 * np.pi * cutoff, analog=True)
    t = np.linspace(0, 1, 100_001)
    _, step = scipy.signal.step((b, a), T=t)
    analog = t[np.flatnonzero(np.abs(step - 1) > 0.01)[-1]]
    assert settling_samples(order, cutoff, SAMPLE_TIME) * SAMPLE_TIME == pytest.approx(
        analog, abs=2 * SAMPLE_TIME
    )


def test_standard_errors_are_calibrated_on_a_linear_regression_monte_carlo():
    rng = np.random.default_rng(20190101)
    m, sigma = 50, 0.5
    t = np.linspace(0, 1, m)
    w = np.stack([np.ones(m), 10 * t, np.sin(6 * t)], axis=1)
    beta = np.array([1.0, -2.0, 3.0])
    true_std = np.sqrt(np.diag(sigma**2 * np.linalg.inv(w.T @ w)))
    estimates, within = [], []
    for _ in range(200):
        fit = least_squares(w, w @ beta + sigma * rng.standard_normal(m))
        estimates.append(fit.values)
        within.append(np.abs(fit.values - beta) <= 2 * fit.std_errors)
    coverage = np.mean(within)
    assert 0.90 <= coverage <= 0.99, coverage  # 95 % expected (t with 47 dof: 94.9 %)
    # The spread of the estimates is the true covariance's (200 draws: ~5 % on a std).
    np.testing.assert_allclose(np.std(estimates, axis=0), true_std, rtol=0.15)


# -- recovery and bias -----------------------------------------------------------------------


def test_derivatives_of_a_smooth_record_are_the_exact_ones():
    rec = emps_record()
    result = idim(rec)
    t = rec.time[result.settings["margin"] :: 10][: result.n_samples]
    _, v, a = motion(t)
    np.testing.assert_allclose(result.velocity, v, atol=1e-6)
    np.testing.assert_allclose(result.regressors[:, 0], a, atol=1e-5)


def test_noise_free_record_recovers_the_emps_parameters():
    errors = relative_errors(idim(emps_record()))
    # The force's Coulomb steps are blurred by the parallel filter near the 26 reversals:
    # about 0.7 % on Fv and 0.8 % on Fc at 100 Hz, 0.1 % on M.
    for name, error in errors.items():
        assert abs(error) < 0.01, (name, error)
    # Without parallel filtering, the regressors of a smooth run are exact.
    for name, error in relative_errors(idim(emps_record(), parallel=False)).items():
        assert abs(error) < 1e-5, (name, error)


def test_coulomb_blur_shrinks_with_a_higher_cutoff():
    rec = emps_record()
    blur = [abs(relative_errors(idim(rec, cutoff=c))["friction.coulomb"]) for c in (50, 200)]
    assert blur[1] < blur[0] / 2


def test_friction_points_are_the_friction_away_from_reversals():
    result = idim(emps_record())
    v, friction = result.friction_points()
    p = EMPS
    expected = p["friction.viscous"] * v + p["friction.coulomb"] * np.sign(v)
    expected = expected + p["friction.offset"]
    moving = np.abs(v) > 0.02
    np.testing.assert_allclose(friction[moving], expected[moving], atol=0.5)
    # Without a mass column the points are the force itself.
    without = idim(emps_record(), columns=("viscous", "coulomb", "offset"))
    np.testing.assert_array_equal(without.friction_points()[1], without.force)


def test_position_noise_biases_the_inertia_toward_zero():
    # Errors in variables: the derivatives amplify the position noise (q'' by the square of
    # the cutoff), so |M error| grows with the noise and M is attenuated.
    clean = abs(relative_errors(idim(emps_record()))["plant.mass"])
    masses = [idim(emps_record(noise=s, seed=1)).value("plant.mass") for s in (1e-6, 1e-5, 1e-4)]
    bias = [abs(m / EMPS["plant.mass"] - 1) for m in masses]
    assert clean < bias[0] < bias[1] < bias[2], (clean, bias)
    assert all(m < EMPS["plant.mass"] for m in masses)
    # A lower cutoff trades the blur of the Coulomb steps for less noise in q''.
    low = idim(emps_record(noise=1e-5, seed=1), cutoff=20.0).value("plant.mass")
    assert abs(low / EMPS["plant.mass"] - 1) < bias[1] / 10


# -- bad settings ----------------------------------------------------------------------------


def exponential_record():
    # q'' = q' / tau exactly: the mass and viscous columns are collinear.
    t = np.arange(3000) * SAMPLE_TIME
    q = 0.01 * np.exp(t / 2.0)
    return record(q, np.ones_like(q))


@pytest.mark.parametrize(
    "rec, kwargs, match",
    [
        (
            emps_record,
            dict(cutoff=600.0),
            "identify.cutoff = 600.0: must be below the Nyquist frequency 500 Hz of the record",
        ),
        (emps_record, dict(cutoff=0.0), r"identify.cutoff = 0.0: must be a number > 0"),
        (
            emps_record,
            dict(columns=("mass", "stiction")),
            "identify.columns: unknown column 'stiction'",
        ),
        (emps_record, dict(columns=()), "identify.columns = \\(\\): must be a non-empty list"),
        (emps_record, dict(order=0), "identify.order = 0: must be an integer >= 1"),
        (emps_record, dict(decimate=0), "identify.decimate = 0: must be an integer >= 1"),
        (emps_record, dict(margin=-1), "identify.margin = -1: must be an integer >= 0"),
        (
            emps_record,
            dict(margin=12498),
            "identify.margin = 12498: leaves 1 rows .* needs at least 5",
        ),
        (emps_record, dict(parallel="yes"), "identify.parallel = 'yes': must be true or false"),
        (lambda: record(np.zeros(2000), np.ones(2000)), {}, "the record never moves"),
        (lambda: record(np.full(2000, 0.3), np.ones(2000)), {}, "the record never moves"),
        (
            lambda: record(0.05 * np.arange(2000) * 1e-3, np.ones(2000)),
            dict(columns=("mass", "viscous")),
            "the record never accelerates",
        ),
        (
            lambda: record(np.arange(2000) ** 2 * 1e-7, np.ones(2000)),
            {},
            "the record never reverses .* 'coulomb' and 'offset' cannot be told apart",
        ),
        (
            exponential_record,
            dict(columns=("mass", "viscous"), margin=300),
            r"rank-deficient .*rank 1 < 2 parameters; nearly dependent: mass, viscous",
        ),
        (
            lambda: record(np.arange(2000) ** 2 * 1e-7, np.ones(2000)),
            dict(columns=("mass", "offset")),
            r"rank-deficient .*rank 1 < 2 parameters; nearly dependent: mass, offset",
        ),
        (
            lambda: record(np.zeros(2000), None),
            {},
            "record.input = None: idim needs the record's input",
        ),
        (lambda: record(np.zeros(2000), np.ones(10)), {}, "record.input: shape"),
        (
            lambda: record(np.zeros(2000), np.ones(2000), sample_time=0.0),
            {},
            "record.sample_time = 0.0: must be a number > 0",
        ),
    ],
)
def test_bad_settings_raise_one_line_naming_the_field(rec, kwargs, match):
    with pytest.raises(ScenarioError, match=match) as error:
        idim(rec(), **kwargs)
    assert "\n" not in str(error.value)


def test_a_record_identifies_without_the_refused_column():
    # A run that never reverses still identifies mass, viscous and offset.
    q = np.arange(3000) ** 3 * 1e-10
    v = np.gradient(q, SAMPLE_TIME)
    a = np.gradient(v, SAMPLE_TIME)
    rec = record(q, 95.0 * a + 200.0 * v - 3.0)
    result = idim(rec, columns=("mass", "viscous", "offset"), parallel=False)
    np.testing.assert_allclose(result.values, [95.0, 200.0, -3.0], rtol=1e-6)
    assert result.names == ("plant.mass", "friction.viscous", "friction.offset")
    assert idim(rec, columns=("offset", "mass"), mass_key="plant.inertia").names == (
        "plant.inertia",
        "friction.offset",
    )
