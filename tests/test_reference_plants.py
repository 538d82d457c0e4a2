"""Checks of the independent NumPy/SciPy reference (tests/reference_plants.py) itself.

Physical invariants and design identities first (fast), then docs/model.md's "Sanity check" numbers
from the 40 s continuous-time loops (slow; each loop takes 1-3 s, solutions cached per module).

Tolerance on the docs/model.md numbers: they are printed to 2 significant digits, so rounding alone
accounts for up to about +-4 % (1.4 stands for 1.35..1.45); a further margin covers reasonable
differences in how an independent loop is integrated (solver, smoothing of the saturation, where
the window's grid falls).  +-15 % keeps the check meaningful: the compensators differ from each
other by far more than that (none / model / oracle are spread by factors of 2-7).
"""

import math

import numpy as np
import pytest
import reference_plants as rp
from scipy.integrate import solve_ivp

# Whole commands, subprocesses or compiles of several programs: deselected by the quick tier
# (pytest -m "not slow"); the full suite, and CI, run them.
pytestmark = pytest.mark.slow

REL = 0.15

# docs/model.md "Sanity check": RMSE of tracked output - r over [20, 40) s, compensation from 20 s
PLANTS_MD_TRACKING = {
    "two_mass": {"none": 1.4e-2, "model": 4.6e-3, "nlga": 4.9e-3, "oracle": 2.1e-3},
    "linear_axis": {"none": 2.9e-5, "model": 1.4e-5, "nlga": 1.5e-5, "oracle": 8.6e-6},
}
PLANTS_MD_LINEAR_AXIS_NLGA_FRICTION_RMSE = 11.0  # N

_LOOPS = {"two_mass": rp.two_mass_loop, "linear_axis": rp.linear_axis_loop}
_CACHE: dict = {}


def _metrics(plant, compensator):
    key = (plant, compensator)
    if key not in _CACHE:
        sol = _LOOPS[plant](compensator, t_end=40.0, switch_on=20.0)
        _CACHE[key] = rp.window_metrics(sol, 20.0, 40.0, dt=1e-3)
    return _CACHE[key]


# ------------------------------------------------------------------------------------------
# friction
# ------------------------------------------------------------------------------------------


def test_friction_stribeck_shape_and_symmetry():
    fr = rp.TWO_MASS_FRICTION
    v = np.array([1e-1, 5e-2, 1e-2, 5e-3])
    F = rp.friction_force(v, fr, 1e-3)
    # odd (offset 0), Stribeck hump: static level near v -> 0+, Coulomb level far out
    np.testing.assert_allclose(rp.friction_force(-v, fr, 1e-3), -F, rtol=1e-14)
    expected = (0.02 + 0.01 * np.exp(-((v / 0.05) ** 2))) * np.tanh(v / 1e-3) + 1e-3 * v
    np.testing.assert_allclose(F, expected, rtol=1e-14)
    hump = F - 1e-3 * v  # Coulomb + Stribeck part rises towards Ts as v -> 0+ (beyond eps)
    assert np.all(np.diff(hump) > 0) and hump[-1] < 0.03 and hump[0] > 0.02
    assert rp.friction_force(0.0, fr, 1e-3) == 0.0
    # linear axis: Stribeck off (static == coulomb), constant offset
    la = rp.LINEAR_AXIS_FRICTION
    assert la["static"] == la["coulomb"]
    np.testing.assert_allclose(rp.friction_force(0.0, la), -3.1648, rtol=1e-14)
    np.testing.assert_allclose(
        rp.friction_force(0.1, la), 20.3935 * math.tanh(100.0) + 20.35034 - 3.1648, rtol=1e-12
    )


def test_default_parameters_are_the_plants_md_ones():
    d = rp.two_mass_defaults()
    assert d["nominal"] == {
        "motor_inertia": 2.0e-3,
        "load_inertia": 6.0e-3,
        "shaft_stiffness": 20.0,
        "shaft_damping": 2.0e-3,
    }
    np.testing.assert_allclose(d["plant"]["motor_inertia"], 2.2e-3, rtol=1e-14)
    np.testing.assert_allclose(d["plant"]["load_inertia"], 6.6e-3, rtol=1e-14)
    assert d["plant"]["shaft_stiffness"] == 20.0 and d["plant"]["shaft_damping"] == 2.0e-3
    la = rp.linear_axis_defaults()
    np.testing.assert_allclose(la["plant"]["mass"], 1.1 * 95.1089, rtol=1e-14)
    assert (
        set(la["friction"])
        == set(d["friction"])
        == {
            "coulomb",
            "static",
            "viscous",
            "stribeck_velocity",
            "offset",
        }
    )
    # resonance / anti-resonance quoted in docs/model.md
    nm = d["nominal"]
    k, jm, jl = nm["shaft_stiffness"], nm["motor_inertia"], nm["load_inertia"]
    assert math.sqrt(k * (1 / jm + 1 / jl)) == pytest.approx(115, rel=0.01)
    assert math.sqrt(k / jl) == pytest.approx(58, rel=0.01)


# ------------------------------------------------------------------------------------------
# two_mass: invariants, decoupled output, linearisation, LQR
# ------------------------------------------------------------------------------------------


def test_two_mass_conserves_energy_without_input_friction_and_damping():
    params = dict(rp.TWO_MASS_PLANT, shaft_damping=0.0)
    x0 = np.array([0.3, -2.0, -0.1, 1.5])
    sol = solve_ivp(
        lambda t, x: rp.two_mass_rhs(x, 0.0, params, friction=None, d=0.0),
        (0.0, 2.0),
        x0,
        method="DOP853",
        rtol=1e-12,
        atol=1e-12,
        dense_output=True,
    )
    E = rp.two_mass_energy(sol.sol(np.linspace(0.0, 2.0, 2001)), params)
    E0 = rp.two_mass_energy(x0, params)
    assert np.max(np.abs(E - E0)) / E0 < 1e-9
    # with damping the energy decays monotonically (sanity of the sign of c)
    damped = dict(params, shaft_damping=2e-3)
    sol = solve_ivp(
        lambda t, x: rp.two_mass_rhs(x, 0.0, damped),
        (0.0, 2.0),
        x0,
        method="DOP853",
        rtol=1e-12,
        atol=1e-12,
        dense_output=True,
    )
    Ed = rp.two_mass_energy(sol.sol(np.linspace(0.0, 2.0, 201)), damped)
    assert np.all(np.diff(Ed) < 0)


def test_two_mass_decoupled_output_closed_form():
    """w_m' = M1 f + M2 with f = -F; the load torque d leaves w_m' alone (L_pd xbar = 0)."""
    rng = np.random.default_rng(0)
    p, fr = rp.TWO_MASS_PLANT, rp.TWO_MASS_FRICTION
    jm, k, c = p["motor_inertia"], p["shaft_stiffness"], p["shaft_damping"]
    for _ in range(20):
        x = rng.normal(size=4)
        u = rng.normal()
        F = float(rp.friction_force(x[1], fr))
        m1 = 1.0 / jm
        m2 = (u - k * (x[0] - x[2]) - c * (x[1] - x[3])) / jm
        dx = rp.two_mass_rhs(x, u, p, fr)
        np.testing.assert_allclose(dx[1], m1 * (-F) + m2, rtol=1e-12)
        dx_d = rp.two_mass_rhs(x, u, p, fr, d=0.7)
        assert dx_d[1] == dx[1]
        np.testing.assert_allclose(dx_d[3] - dx[3], 0.7 / p["load_inertia"], rtol=1e-12)


def test_two_mass_hand_linearisation_matches_finite_differences_of_the_rhs():
    A, B = rp.two_mass_linearisation(rp.TWO_MASS_NOMINAL)
    h = 1e-6
    f = lambda x, u: rp.two_mass_rhs(x, u, rp.TWO_MASS_NOMINAL, friction=None)  # noqa: E731
    Afd = np.column_stack([(f(h * e, 0.0) - f(-h * e, 0.0)) / (2 * h) for e in np.eye(4)])
    Bfd = (f(np.zeros(4), h) - f(np.zeros(4), -h)) / (2 * h)
    np.testing.assert_allclose(A, Afd, rtol=1e-7, atol=1e-6)
    np.testing.assert_allclose(B.ravel(), Bfd, rtol=1e-7)


def test_two_mass_lqr_riccati_residual_and_stability():
    K, S, A, B, Q, R = rp.two_mass_lqr()
    res = A.T @ S + S @ A - S @ B @ np.linalg.solve(R, B.T) @ S + Q
    assert np.max(np.abs(res)) < 1e-9 * max(1.0, np.max(np.abs(S @ A)))
    np.testing.assert_allclose(S, S.T, atol=1e-12 * np.max(np.abs(S)))
    assert np.all(np.linalg.eigvalsh((S + S.T) / 2) > 0)
    np.testing.assert_allclose(K, (B.T @ S).ravel() / R[0, 0], rtol=1e-12)
    poles = np.linalg.eigvals(A - B @ K[None, :])
    assert np.max(poles.real) < -1.0
    # the +10 % inertia plant is stable under the nominal gain too
    Ap, Bp = rp.two_mass_linearisation(rp.TWO_MASS_PLANT)
    assert np.max(np.linalg.eigvals(Ap - Bp @ K[None, :]).real) < -1.0
    # docs/model.md: peak torque about 0.13 N m, at t = 0 where x_ref jumps to [0, r', 0, r']
    rd0 = 2 * math.pi / rp.TWO_MASS_REFERENCE["period"] * rp.TWO_MASS_REFERENCE["amplitude"]
    assert (K[1] + K[3]) * rd0 == pytest.approx(0.13, rel=0.05)


# ------------------------------------------------------------------------------------------
# linear_axis
# ------------------------------------------------------------------------------------------


def test_linear_axis_gain_and_stability():
    K = rp.linear_axis_gain()
    np.testing.assert_allclose(K, [1.3707e6, 8557], rtol=1e-4)
    for mass in (rp.LINEAR_AXIS_NOMINAL["mass"], rp.LINEAR_AXIS_PLANT["mass"]):
        A = np.array([[0.0, 1.0], [0.0, 0.0]])
        B = np.array([[0.0], [1.0 / mass]])
        assert np.max(np.linalg.eigvals(A - B @ K[None, :]).real) < -10.0
    x = np.array([0.01, -0.05])
    fr = rp.LINEAR_AXIS_FRICTION
    np.testing.assert_allclose(
        rp.linear_axis_rhs(x, 12.0, rp.LINEAR_AXIS_PLANT, fr)[1],
        (12.0 - rp.friction_force(-0.05, fr)) / rp.LINEAR_AXIS_PLANT["mass"],
        rtol=1e-14,
    )


# ------------------------------------------------------------------------------------------
# NLGA filter and switching, on short runs
# ------------------------------------------------------------------------------------------

_CONSTANT_FRICTION = {
    "coulomb": 0.0,
    "static": 0.0,
    "viscous": 0.0,
    "stribeck_velocity": 1.0,
    "offset": None,
}


@pytest.mark.parametrize(
    "plant, offset, t_end",
    [("two_mass", 0.015, 2.0), ("linear_axis", 7.5, 4.0)],
)
def test_nlga_recovers_a_constant_fault_with_an_exact_model(plant, offset, t_end):
    """docs/model.md: M1b -> M1/lam, P -> beta N^2 / M1b^2, f_hat -> f = -F for a constant F."""
    fr = dict(_CONSTANT_FRICTION, offset=offset)
    nominal = rp.TWO_MASS_PLANT if plant == "two_mass" else rp.LINEAR_AXIS_PLANT
    sol = _LOOPS[plant]("none", t_end=t_end, switch_on=t_end, nominal=nominal, friction=fr)
    n = sol.config["n"]
    zT = sol.y[:, -1]
    m1 = 1.0 / (nominal["motor_inertia"] if plant == "two_mass" else nominal["mass"])
    m1b = zT[n]
    np.testing.assert_allclose(m1b, m1 / rp.LAM, rtol=1e-6)
    np.testing.assert_allclose(zT[n + 3], rp.BETA * (1 + m1b**2) / m1b**2, rtol=1e-3)
    np.testing.assert_allclose(-zT[n + 4], offset, rtol=1e-6)


def test_compensation_is_off_before_switch_on():
    sols = {c: rp.two_mass_loop(c, t_end=1.0, switch_on=0.5) for c in rp.COMPENSATORS}
    t = rp.window_grid(0.0, 0.5, 1e-3)
    ref = sols["none"].sol(t)
    for c in ("nlga", "model", "oracle"):
        np.testing.assert_allclose(sols[c].sol(t), ref, rtol=1e-6, atol=1e-9)
        s = rp.loop_signals(sols[c], np.array([0.25, 0.75]))
        assert s["compensation"][0] == 0.0 and s["compensation"][1] != 0.0
        assert sols[c].t[-1] == 1.0 and np.all(np.diff(sols[c].t) > 0)


# ------------------------------------------------------------------------------------------
# docs/model.md sanity-check numbers (40 s loops)
# ------------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("compensator", ["none", "model", "nlga", "oracle"])
@pytest.mark.parametrize("plant", ["two_mass", "linear_axis"])
def test_tracking_rmse_matches_plants_md(plant, compensator):
    got = _metrics(plant, compensator)["tracking_rmse"]
    assert got == pytest.approx(PLANTS_MD_TRACKING[plant][compensator], rel=REL)


@pytest.mark.slow
@pytest.mark.parametrize("plant", ["two_mass", "linear_axis"])
def test_compensators_rank_as_expected(plant):
    e = {c: _metrics(plant, c)["tracking_rmse"] for c in rp.COMPENSATORS}
    assert e["oracle"] < e["model"] < e["none"]
    assert e["oracle"] < e["nlga"] < e["none"]
    assert e["none"] > 1.8 * max(e["model"], e["nlga"])


@pytest.mark.slow
def test_linear_axis_nlga_friction_estimate_rmse_near_11_newton():
    got = _metrics("linear_axis", "nlga")["friction_nlga_rmse"]
    assert got == pytest.approx(PLANTS_MD_LINEAR_AXIS_NLGA_FRICTION_RMSE, rel=REL)
    # the input stays inside the amplifier range once the start-up transient is over
    assert _metrics("linear_axis", "nlga")["peak_input"] < rp.LINEAR_AXIS_MAX_INPUT
