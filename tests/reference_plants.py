"""Independent NumPy/SciPy reference for the ``two_mass`` and ``linear_axis`` plants.

Written from the model document (``docs/model.md``) only; it imports nothing
from jaxftc, so tests can hold jaxftc against it.  Everything runs in continuous time (plant,
controller, NLGA filter, the model-based compensator's low-pass) and is integrated with
``scipy.integrate.solve_ivp``.

Conventions (docs/model.md):

* friction on the sliding velocity ``v``:
  ``F(v) = [Fc + (Fs - Fc) exp(-(v/vs)^2)] tanh(v/eps) + Fv v + offset``;
* plant ``x' = n(x) + g(x)(u - F) + p_d d`` (no disturbance here, ``d = 0`` in the loops);
* control ``u = -K (x - x_ref) + F_comp``, optionally clipped to ``|u| <= max_input``; the applied
  (clipped) ``u`` is what the plant and the filter's ``M2`` see;
* NLGA filter on the decoupled output ``y`` (``y' = M1 f + M2``, fault ``f = -F``) with the nominal
  parameters, friction estimate ``F_hat = -f_hat``;
* compensators ``none``, ``nlga`` (``-f_hat``), ``model`` (``Fc tanh(v_f/eps) + Fv v_f + offset``
  on the velocity low-passed by ``lam/(s+lam)``) and ``oracle`` (the true ``F`` at the current
  state), switched on at ``switch_on``; the filter and the low-pass run all the time.

Loop state ``z = [x..., M1_bar, M2_bar, y_bar_bar, P, f_hat, v_f]``.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import OdeSolution, solve_ivp
from scipy.linalg import solve_continuous_are

COMPENSATORS = ("none", "nlga", "model", "oracle")

# --------------------------------------------------------------------------------------------
# defaults (docs/model.md)
# --------------------------------------------------------------------------------------------

TWO_MASS_NOMINAL = {
    "motor_inertia": 2.0e-3,
    "load_inertia": 6.0e-3,
    "shaft_stiffness": 20.0,
    "shaft_damping": 2.0e-3,
}
TWO_MASS_PLANT = {
    **TWO_MASS_NOMINAL,
    "motor_inertia": 1.1 * TWO_MASS_NOMINAL["motor_inertia"],
    "load_inertia": 1.1 * TWO_MASS_NOMINAL["load_inertia"],
}
TWO_MASS_FRICTION = {
    "coulomb": 0.02,
    "static": 0.03,
    "viscous": 1.0e-3,
    "stribeck_velocity": 0.05,
    "offset": 0.0,
}
TWO_MASS_REFERENCE = {"amplitude": 1.0, "period": 10.0}
TWO_MASS_Q = (10.0, 0.1, 10.0, 0.1)
TWO_MASS_R = 10.0

LINEAR_AXIS_NOMINAL = {"mass": 95.1089}
LINEAR_AXIS_PLANT = {"mass": 1.1 * LINEAR_AXIS_NOMINAL["mass"]}
LINEAR_AXIS_FRICTION = {
    "coulomb": 20.3935,
    "static": 20.3935,  # Stribeck off
    "viscous": 203.5034,
    "stribeck_velocity": 0.01,  # irrelevant while static == coulomb
    "offset": -3.1648,
}
LINEAR_AXIS_REFERENCE = {"amplitude": 0.1, "period": 5.0}
LINEAR_AXIS_DRIVE_GAIN = 35.15  # N/V
LINEAR_AXIS_KP = 160.18  # 1/s
LINEAR_AXIS_KV = 243.45  # V/(m/s)
LINEAR_AXIS_MAX_INPUT = 351.5  # N (35.15 N/V x 10 V)

BETA = 12.0
LAM = 8.8
P0 = 1.0


def two_mass_defaults() -> dict:
    """Fresh copies of the default ``plant``, ``nominal``, ``friction`` and ``reference`` dicts."""
    return {
        "plant": dict(TWO_MASS_PLANT),
        "nominal": dict(TWO_MASS_NOMINAL),
        "friction": dict(TWO_MASS_FRICTION),
        "reference": dict(TWO_MASS_REFERENCE),
    }


def linear_axis_defaults() -> dict:
    """Fresh copies of the default ``plant``, ``nominal``, ``friction`` and ``reference`` dicts."""
    return {
        "plant": dict(LINEAR_AXIS_PLANT),
        "nominal": dict(LINEAR_AXIS_NOMINAL),
        "friction": dict(LINEAR_AXIS_FRICTION),
        "reference": dict(LINEAR_AXIS_REFERENCE),
    }


# --------------------------------------------------------------------------------------------
# friction
# --------------------------------------------------------------------------------------------


def friction_force(v, friction: dict, epsilon: float = 1e-3):
    """Stribeck friction with ``sign`` smoothed by ``tanh(v/epsilon)``, plus the constant offset.

    Works on floats and on NumPy arrays.
    """
    fc = friction["coulomb"]
    fs = friction["static"]
    fv = friction["viscous"]
    vs = friction["stribeck_velocity"]
    off = friction.get("offset", 0.0)
    v = np.asarray(v, dtype=float)
    return (fc + (fs - fc) * np.exp(-((v / vs) ** 2))) * np.tanh(v / epsilon) + fv * v + off


def _friction_scalar(v, fc, fs, fv, vs, off, eps):
    return (fc + (fs - fc) * math.exp(-((v / vs) ** 2))) * math.tanh(v / eps) + fv * v + off


def model_compensation(v_f, friction: dict, epsilon: float = 1e-3):
    """Model-based compensator (paper Eq. 17: Coulomb + viscous, + offset) on the filtered v."""
    v_f = np.asarray(v_f, dtype=float)
    return (
        friction["coulomb"] * np.tanh(v_f / epsilon)
        + friction["viscous"] * v_f
        + friction.get("offset", 0.0)
    )


# --------------------------------------------------------------------------------------------
# reference
# --------------------------------------------------------------------------------------------


def sine_reference(t, amplitude: float, period: float):
    """``r = A sin(2 pi t / T)`` and ``r' = A (2 pi / T) cos(2 pi t / T)``."""
    w = 2.0 * np.pi / period
    t = np.asarray(t, dtype=float)
    return amplitude * np.sin(w * t), amplitude * w * np.cos(w * t)


# --------------------------------------------------------------------------------------------
# two_mass: plant, linearisation, LQR
# --------------------------------------------------------------------------------------------


def two_mass_rhs(x, u=0.0, params=None, friction=None, epsilon: float = 1e-3, d: float = 0.0):
    """Open-loop plant ``x' = f(x, u)``, ``x = [theta_m, omega_m, theta_l, omega_l]``.

    ``J_m w_m' = u - F(w_m) - k dth - c dw``, ``J_l w_l' = k dth + c dw + d``.
    ``friction=None`` means no friction.
    """
    p = TWO_MASS_PLANT if params is None else params
    jm, jl = p["motor_inertia"], p["load_inertia"]
    k, c = p["shaft_stiffness"], p["shaft_damping"]
    th_m, w_m, th_l, w_l = (float(s) for s in x)
    fr = 0.0 if friction is None else float(friction_force(w_m, friction, epsilon))
    shaft = k * (th_m - th_l) + c * (w_m - w_l)
    return np.array([w_m, (u - fr - shaft) / jm, w_l, (shaft + d) / jl])


def two_mass_energy(x, params=None):
    """``J_m w_m^2/2 + J_l w_l^2/2 + k dth^2/2`` (conserved when ``u = F = d = c = 0``)."""
    p = TWO_MASS_PLANT if params is None else params
    x = np.asarray(x, dtype=float)
    th_m, w_m, th_l, w_l = x[0], x[1], x[2], x[3]
    return (
        0.5 * p["motor_inertia"] * w_m**2
        + 0.5 * p["load_inertia"] * w_l**2
        + 0.5 * p["shaft_stiffness"] * (th_m - th_l) ** 2
    )


def two_mass_linearisation(nominal=None):
    """Hand-derived ``A, B`` at the origin (frictionless), ``x = [th_m, w_m, th_l, w_l]``."""
    p = TWO_MASS_NOMINAL if nominal is None else nominal
    jm, jl = p["motor_inertia"], p["load_inertia"]
    k, c = p["shaft_stiffness"], p["shaft_damping"]
    A = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [-k / jm, -c / jm, k / jm, c / jm],
            [0.0, 0.0, 0.0, 1.0],
            [k / jl, c / jl, -k / jl, -c / jl],
        ]
    )
    B = np.array([[0.0], [1.0 / jm], [0.0], [0.0]])
    return A, B


def two_mass_lqr(nominal=None, Q=TWO_MASS_Q, R=TWO_MASS_R):
    """LQR gain ``K`` (shape (4,)), Riccati solution ``S`` and ``A, B, Q, R`` used.

    ``S`` solves ``A'S + SA - S B R^-1 B' S + Q = 0`` and ``K = R^-1 B' S``.
    """
    A, B = two_mass_linearisation(nominal)
    Qm = np.diag(np.asarray(Q, dtype=float))
    Rm = np.atleast_2d(np.asarray(R, dtype=float))
    S = solve_continuous_are(A, B, Qm, Rm)
    K = np.linalg.solve(Rm, B.T @ S).ravel()
    return K, S, A, B, Qm, Rm


# --------------------------------------------------------------------------------------------
# linear_axis: plant, gain
# --------------------------------------------------------------------------------------------


def linear_axis_rhs(x, u=0.0, params=None, friction=None, epsilon: float = 1e-3):
    """Open-loop plant ``M q'' = u - F(q') - F_off``, ``x = [q, q']`` (offset: in ``friction``)."""
    p = LINEAR_AXIS_PLANT if params is None else params
    q, qd = (float(s) for s in x)
    fr = 0.0 if friction is None else float(friction_force(qd, friction, epsilon))
    return np.array([qd, (u - fr) / p["mass"]])


def linear_axis_gain(kp=LINEAR_AXIS_KP, kv=LINEAR_AXIS_KV, drive_gain=LINEAR_AXIS_DRIVE_GAIN):
    """Published P-PI cascade as state feedback: ``K = drive_gain * Kv * [Kp, 1]``."""
    return drive_gain * kv * np.array([kp, 1.0])


# --------------------------------------------------------------------------------------------
# the closed loop (generic part)
# --------------------------------------------------------------------------------------------


def _controller(cfg):
    """Return ``control(t, z, active) -> (u_applied, u_fb, F_comp, F_true)`` with scalar math."""
    K = [float(k) for k in cfg["K"]]
    n = cfg["n"]
    iv = cfg["velocity_index"]
    A, w = cfg["amplitude"], 2.0 * math.pi / cfg["period"]
    ff = cfg["velocity_feedforward"]
    ref_map = cfg["ref_map"]  # per state: 0 -> r, 1 -> r'
    fr = cfg["friction"]
    fc, fs, fv = fr["coulomb"], fr["static"], fr["viscous"]
    vs, off = fr["stribeck_velocity"], fr.get("offset", 0.0)
    eps = cfg["epsilon"]
    comp = cfg["compensator"]
    umax = cfg["max_input"]
    i_fh, i_vf = n + 4, n + 5

    def control(t, z, active):
        r = A * math.sin(w * t)
        rd = A * w * math.cos(w * t) if ff else 0.0
        ufb = 0.0
        for i in range(n):
            ufb -= K[i] * (z[i] - (r if ref_map[i] == 0 else rd))
        v = z[iv]
        f_true = _friction_scalar(v, fc, fs, fv, vs, off, eps)
        if not active or comp == "none":
            fcomp = 0.0
        elif comp == "nlga":
            fcomp = -z[i_fh]
        elif comp == "model":
            vf = z[i_vf]
            fcomp = fc * math.tanh(vf / eps) + fv * vf + off
        elif comp == "oracle":
            fcomp = f_true
        else:  # pragma: no cover - checked in _check_compensator
            raise ValueError(comp)
        u = ufb + fcomp
        if umax is not None:
            u = min(max(u, -umax), umax)
        return u, ufb, fcomp, f_true

    return control


def _loop_rhs(cfg, active):
    control = _controller(cfg)
    n = cfg["n"]
    iv = cfg["velocity_index"]
    plant_deriv = cfg["plant_deriv"]
    filter_model = cfg["filter_model"]
    beta, lam = cfg["beta"], cfg["lam"]

    def rhs(t, z):
        u, _, _, f_true = control(t, z, active)
        dx = plant_deriv(z, u, f_true)
        y, m1, m2 = filter_model(z, u)
        m1b, m2b, yb, P, fh, vf = z[n], z[n + 1], z[n + 2], z[n + 3], z[n + 4], z[n + 5]
        n2 = 1.0 + m1b * m1b
        e = (y - m1b * fh - m2b - lam * yb) / n2
        return [
            *dx,
            -lam * m1b + m1,
            -lam * m2b + m2,
            -lam * yb + y,
            beta * P - P * P * m1b * m1b / n2,
            P * e * m1b,
            lam * (z[iv] - vf),
        ]

    return rhs


def _check_compensator(compensator):
    if compensator not in COMPENSATORS:
        raise ValueError(f"compensator must be one of {COMPENSATORS}, got {compensator!r}")


def _run(cfg, t_end, switch_on, method, rtol, atol, max_step):
    z0 = np.zeros(cfg["n"] + 6)
    z0[cfg["n"] + 3] = cfg["p0"]
    kw = {"method": method, "rtol": rtol, "atol": atol, "max_step": max_step, "dense_output": True}
    if cfg["compensator"] == "none" or switch_on >= t_end:
        sol = solve_ivp(_loop_rhs(cfg, False), (0.0, t_end), z0, **kw)
        segs = [sol]
    elif switch_on <= 0.0:
        sol = solve_ivp(_loop_rhs(cfg, True), (0.0, t_end), z0, **kw)
        segs = [sol]
    else:
        # integrate in two pieces so the solver never steps across the switch (u jumps there)
        s1 = solve_ivp(_loop_rhs(cfg, False), (0.0, switch_on), z0, **kw)
        if s1.status != 0:
            raise RuntimeError(f"solve_ivp failed before the switch: {s1.message}")
        s2 = solve_ivp(_loop_rhs(cfg, True), (switch_on, t_end), s1.y[:, -1], **kw)
        segs = [s1, s2]
        sol = s2
        sol.t = np.concatenate([s1.t, s2.t[1:]])
        sol.y = np.concatenate([s1.y, s2.y[:, 1:]], axis=1)
        sol.sol = OdeSolution(
            np.concatenate([s1.sol.ts, s2.sol.ts[1:]]),
            list(s1.sol.interpolants) + list(s2.sol.interpolants),
        )
        for key in ("nfev", "njev", "nlu"):
            sol[key] = s1[key] + s2[key]
    if sol.status != 0:
        raise RuntimeError(f"solve_ivp failed: {sol.message}")
    cfg = dict(cfg, switch_on=float(switch_on), t_end=float(t_end))
    sol.config = cfg
    sol.segments = len(segs)
    return sol


def _base_cfg(compensator, friction, epsilon, amplitude, period, beta, lam, p0, ff, max_input):
    _check_compensator(compensator)
    return {
        "compensator": compensator,
        "friction": dict(friction),
        "epsilon": float(epsilon),
        "amplitude": float(amplitude),
        "period": float(period),
        "beta": float(beta),
        "lam": float(lam),
        "p0": float(p0),
        "velocity_feedforward": bool(ff),
        "max_input": None if max_input is None else float(max_input),
    }


# --------------------------------------------------------------------------------------------
# public loops
# --------------------------------------------------------------------------------------------


def two_mass_loop(
    compensator: str = "none",
    t_end: float = 40.0,
    switch_on: float = 20.0,
    plant: dict | None = None,
    nominal: dict | None = None,
    friction: dict | None = None,
    epsilon: float = 1e-3,
    *,
    amplitude: float = TWO_MASS_REFERENCE["amplitude"],
    period: float = TWO_MASS_REFERENCE["period"],
    Q=TWO_MASS_Q,
    R=TWO_MASS_R,
    K=None,
    max_input: float | None = None,
    velocity_feedforward: bool = True,
    beta: float = BETA,
    lam: float = LAM,
    p0: float = P0,
    method: str = "LSODA",
    rtol: float = 1e-9,
    atol: float = 1e-12,
    max_step: float = 2e-3,
):
    """Continuous-time two-mass loop; returns solve_ivp's OdeResult (``dense_output`` on).

    The result also carries ``.config`` (everything :func:`loop_signals` needs, including ``K``).
    State ``z = [th_m, w_m, th_l, w_l, M1b, M2b, ybb, P, f_hat, v_f]``.
    """
    p = dict(TWO_MASS_PLANT if plant is None else plant)
    nm = dict(TWO_MASS_NOMINAL if nominal is None else nominal)
    fr = TWO_MASS_FRICTION if friction is None else friction
    if K is None:
        K = two_mass_lqr(nm, Q, R)[0]
    cfg = _base_cfg(
        compensator, fr, epsilon, amplitude, period, beta, lam, p0, velocity_feedforward, max_input
    )
    jm, jl, k, c = p["motor_inertia"], p["load_inertia"], p["shaft_stiffness"], p["shaft_damping"]
    jmn, kn, cn = nm["motor_inertia"], nm["shaft_stiffness"], nm["shaft_damping"]

    def plant_deriv(z, u, f):
        shaft = k * (z[0] - z[2]) + c * (z[1] - z[3])
        return (z[1], (u - f - shaft) / jm, z[3], shaft / jl)

    def filter_model(z, u):  # y = w_m, M1 = 1/J_m, M2 = (u - k dth - c dw)/J_m, nominal
        return z[1], 1.0 / jmn, (u - kn * (z[0] - z[2]) - cn * (z[1] - z[3])) / jmn

    cfg.update(
        plant_name="two_mass",
        n=4,
        velocity_index=1,
        output_index=2,
        ref_map=(0, 1, 0, 1),
        K=np.asarray(K, dtype=float).ravel(),
        plant=p,
        nominal=nm,
        plant_deriv=plant_deriv,
        filter_model=filter_model,
    )
    return _run(cfg, t_end, switch_on, method, rtol, atol, max_step)


def linear_axis_loop(
    compensator: str = "none",
    t_end: float = 40.0,
    switch_on: float = 20.0,
    plant: dict | None = None,
    nominal: dict | None = None,
    friction: dict | None = None,
    epsilon: float = 1e-3,
    *,
    amplitude: float = LINEAR_AXIS_REFERENCE["amplitude"],
    period: float = LINEAR_AXIS_REFERENCE["period"],
    K=None,
    max_input: float | None = LINEAR_AXIS_MAX_INPUT,
    velocity_feedforward: bool = True,
    beta: float = BETA,
    lam: float = LAM,
    p0: float = P0,
    method: str = "LSODA",
    rtol: float = 1e-9,
    atol: float = 1e-12,
    max_step: float = 1e-3,
):
    """Continuous-time EMPS linear-axis loop; returns solve_ivp's OdeResult (``dense_output`` on).

    Default gain: the published cascade :func:`linear_axis_gain`; saturation ``|u| <= 351.5 N``.
    State ``z = [q, q', M1b, M2b, ybb, P, f_hat, v_f]``.
    """
    p = dict(LINEAR_AXIS_PLANT if plant is None else plant)
    nm = dict(LINEAR_AXIS_NOMINAL if nominal is None else nominal)
    fr = LINEAR_AXIS_FRICTION if friction is None else friction
    if K is None:
        K = linear_axis_gain()
    cfg = _base_cfg(
        compensator, fr, epsilon, amplitude, period, beta, lam, p0, velocity_feedforward, max_input
    )
    m, mn = p["mass"], nm["mass"]

    def plant_deriv(z, u, f):  # f includes the offset
        return (z[1], (u - f) / m)

    def filter_model(z, u):  # y = q', M1 = 1/M, M2 = u/M, nominal
        return z[1], 1.0 / mn, u / mn

    cfg.update(
        plant_name="linear_axis",
        n=2,
        velocity_index=1,
        output_index=0,
        ref_map=(0, 1),
        K=np.asarray(K, dtype=float).ravel(),
        plant=p,
        nominal=nm,
        plant_deriv=plant_deriv,
        filter_model=filter_model,
    )
    return _run(cfg, t_end, switch_on, method, rtol, atol, max_step)


# --------------------------------------------------------------------------------------------
# post-processing
# --------------------------------------------------------------------------------------------


def loop_signals(sol, t) -> dict:
    """Signals of a loop result on the grid ``t`` (from the dense output).

    Keys: ``t``, ``output`` (two_mass: theta_l; linear_axis: q), ``reference`` (r), ``error``
    (output - r), ``velocity`` (sliding velocity), ``friction_true`` (F(v) incl. offset),
    ``friction_nlga`` (-f_hat), ``friction_model`` (model compensator value, whether applied or
    not), ``P``, ``u`` (applied), ``u_feedback`` and ``compensation`` (F_comp actually added).
    """
    cfg = sol.config
    t = np.atleast_1d(np.asarray(t, dtype=float))
    z = sol.sol(t)
    n = cfg["n"]
    control = _controller(cfg)
    u = np.empty_like(t)
    ufb = np.empty_like(t)
    fcomp = np.empty_like(t)
    for j, tj in enumerate(t):
        active = cfg["compensator"] != "none" and tj >= cfg["switch_on"]
        u[j], ufb[j], fcomp[j], _ = control(tj, z[:, j], active)
    r, _ = sine_reference(t, cfg["amplitude"], cfg["period"])
    out = z[cfg["output_index"]]
    v = z[cfg["velocity_index"]]
    return {
        "t": t,
        "state": z[:n],
        "output": out,
        "reference": r,
        "error": out - r,
        "velocity": v,
        "friction_true": friction_force(v, cfg["friction"], cfg["epsilon"]),
        "friction_nlga": -z[n + 4],
        "friction_model": model_compensation(z[n + 5], cfg["friction"], cfg["epsilon"]),
        "P": z[n + 3],
        "u": u,
        "u_feedback": ufb,
        "compensation": fcomp,
    }


def window_grid(t0: float, t1: float, dt: float = 1e-3):
    """Grid ``t0, t0 + dt, ...`` strictly below ``t1`` (the half-open window ``[t0, t1)``)."""
    n = int(round((t1 - t0) / dt))
    return t0 + dt * np.arange(n)


def rmse(a) -> float:
    a = np.asarray(a, dtype=float)
    return float(np.sqrt(np.mean(a * a)))


def window_metrics(sol, t0: float | None = None, t1: float | None = None, dt: float = 1e-3):
    """Tracking RMSE and NLGA friction-estimate RMSE over ``[t0, t1)`` (default: switch to end)."""
    cfg = sol.config
    t0 = cfg["switch_on"] if t0 is None else t0
    t1 = cfg["t_end"] if t1 is None else t1
    s = loop_signals(sol, window_grid(t0, t1, dt))
    return {
        "tracking_rmse": rmse(s["error"]),
        "friction_nlga_rmse": rmse(s["friction_nlga"] - s["friction_true"]),
        "friction_model_rmse": rmse(s["friction_model"] - s["friction_true"]),
        "peak_input": float(np.max(np.abs(s["u"]))),
    }
