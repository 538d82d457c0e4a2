"""What a user would write without jaxftc: the same filter and closed loop in NumPy, in pure
Python and with python-control, written from docs/model.md (not from jaxftc's code).

Every implementation here takes its parameters from a built :class:`jaxftc.ClosedLoop` (or
:class:`jaxftc.adaptive_filter.FilterParams`) so the benchmarks compare like with like, and the
noise and disturbance realisation of the jaxftc rollout (:func:`realisation`) so that the
trajectories can be cross-checked sample by sample.

Conventions shared with jaxftc (docs/model.md, ``jaxftc.rollout`` module docstring): at sample ``k``
the state is measured with noise, ``u_k = -K (x_meas - x_ref) + F_comp`` with the filter's
estimate from the samples before ``k``, the filter is updated with ``(y_k, M1_k, M2_k)``, and the
plant is integrated over the sample by RK4 with ``u_k`` and ``d_k`` held. The filter uses the
simplified ``M1 = 1/(M + m)``, ``M2 = u/(M + m)`` (docs/model.md) rather than automatic
differentiation, which makes the comparison an independent check of jaxftc's NLGA design too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

# -- filter ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FilterConstants:
    """Per-sample constants of the exact-over-a-sample discretisation (module docstring of
    ``jaxftc.adaptive_filter``), computed in float64 and stored in the working dtype."""

    bandwidth: Any
    decay: Any  # exp(-lam T)
    gain: Any  # (1 - exp(-lam T)) / lam: held input
    ramp_gain: Any  # int_0^T exp(-lam (T - s)) s / T ds = 1/lam - gain / (lam T): ramp input
    growth: Any  # exp(beta T)
    growth_integral: Any  # (exp(beta T) - 1) / beta
    sample_time: Any
    initial_covariance: Any
    max_covariance: Any
    dtype: Any


def filter_constants(params, sample_time: float, dtype) -> FilterConstants:
    """From ``(forgetting_factor, bandwidth, initial_covariance, max_covariance)``."""
    beta, lam, p0, pmax = (float(np.asarray(v)) for v in params)
    t = float(sample_time)
    gain = -math.expm1(-lam * t) / lam
    c = dict(
        bandwidth=lam,
        decay=math.exp(-lam * t),
        gain=gain,
        ramp_gain=1.0 / lam - gain / (lam * t),
        growth=math.exp(beta * t),
        growth_integral=math.expm1(beta * t) / beta,
        sample_time=t,
        initial_covariance=p0,
        max_covariance=pmax,
    )
    dt = np.dtype(dtype)
    return FilterConstants(**{k: dt.type(v) for k, v in c.items()}, dtype=dt)


def numpy_filter_init(c: FilterConstants, batch: int) -> dict:
    z = np.zeros(batch, c.dtype)
    return dict(m1f=z, m2f=z, yf=z, cov=np.full(batch, c.initial_covariance), fhat=z, last=None)


def numpy_filter_update(c: FilterConstants, s: dict, y, m1, m2) -> dict:
    """One sample of the filter on arrays of shape ``(batch,)`` (a new state dict)."""
    m1f, m2f, yf, cov, fhat = s["m1f"], s["m2f"], s["yf"], s["cov"], s["fhat"]
    if s["last"] is not None:  # bring the low-pass filters from the previous sample to this one
        y0, a0, b0 = s["last"]
        m1f = c.decay * m1f + c.gain * a0
        m2f = c.decay * m2f + c.gain * b0
        yf = c.decay * yf + c.gain * y0 + c.ramp_gain * (y - y0)
    m1f2 = m1f * m1f
    n2 = 1.0 + m1f2
    eps = (y - m1f * fhat - m2f - c.bandwidth * yf) / n2
    z = cov * m1f2 / n2 * c.sample_time
    small = z < 1e-4
    safe = np.where(small, 1.0, z)
    phi = np.where(small, 1.0 - 0.5 * z + z * z / 6.0, -np.expm1(-safe) / safe)
    fhat = fhat + c.sample_time * phi * (cov * eps * m1f)
    cov = np.minimum(cov * c.growth / (1.0 + m1f2 / n2 * cov * c.growth_integral), c.max_covariance)
    return dict(m1f=m1f, m2f=m2f, yf=yf, cov=cov, fhat=fhat, last=(y, m1, m2))


def numpy_filter_run(params, output, m1, m2, sample_time: float):
    """The filter over recorded streams of shape ``(n_samples, batch)``, vectorised over the
    batch. Returns the friction estimate in force before each sample, ``(n_samples, batch)``."""
    output, m1, m2 = (np.asarray(a) for a in (output, m1, m2))
    c = filter_constants(params, sample_time, output.dtype)
    s = numpy_filter_init(c, output.shape[1])
    est = np.empty_like(output)
    for k in range(output.shape[0]):
        est[k] = -s["fhat"]
        s = numpy_filter_update(c, s, output[k], m1[k], m2[k])
    return est


def python_filter_step(coeffs, state, y: float, a: float, b: float, first: bool):
    """One sample of the filter on Python floats.

    Args:
        coeffs: ``(lam, decay, gain, ramp, growth, growth_integral, T, P_max)``.
        state: ``(m1f, m2f, yf, P, fhat, y_prev, m1_prev, m2_prev)``.
        y, a, b: this sample's output, ``M1``, ``M2``.
        first: no previous sample (the low-pass filters stay at rest).
    """
    lam, decay, gain, ramp, growth, gi, t, pmax = coeffs
    m1f, m2f, yf, cov, fhat, y0, a0, b0 = state
    if not first:
        m1f = decay * m1f + gain * a0
        m2f = decay * m2f + gain * b0
        yf = decay * yf + gain * y0 + ramp * (y - y0)
    n2 = 1.0 + m1f * m1f
    eps = (y - m1f * fhat - m2f - lam * yf) / n2
    z = cov * m1f * m1f / n2 * t
    phi = 1.0 - 0.5 * z + z * z / 6.0 if z < 1e-4 else -math.expm1(-z) / z
    fhat = fhat + t * phi * cov * eps * m1f
    cov = min(cov * growth / (1.0 + m1f * m1f / n2 * cov * gi), pmax)
    return (m1f, m2f, yf, cov, fhat, y, a, b)


def python_filter_run(params, output, m1, m2, sample_time: float) -> list[float]:
    """The filter as a per-sample loop on Python floats (float64), one stream of length n."""
    beta, lam, p0, pmax = (float(np.asarray(v)) for v in params)
    t = float(sample_time)
    decay = math.exp(-lam * t)
    gain = -math.expm1(-lam * t) / lam
    ramp = 1.0 / lam - gain / (lam * t)
    coeffs = (lam, decay, gain, ramp, math.exp(beta * t), math.expm1(beta * t) / beta, t, pmax)
    state = (0.0, 0.0, 0.0, p0, 0.0, 0.0, 0.0, 0.0)
    est = []
    for k, (y, a, b) in enumerate(zip(output.tolist(), m1.tolist(), m2.tolist(), strict=True)):
        est.append(-state[4])
        state = python_filter_step(coeffs, state, y, a, b, k == 0)
    return est


# -- closed loop -------------------------------------------------------------------------------


@dataclass(frozen=True)
class LoopConstants:
    """The floats of a :class:`jaxftc.ClosedLoop` as NumPy scalars of the working dtype."""

    dtype: Any
    n_steps: int
    substeps: int
    friction_model: str
    plant: tuple  # M, m, L, g of the simulated plant
    nominal: tuple  # M, m, L, g of the filter's model
    coulomb: Any
    static: Any
    viscous: Any
    stribeck_velocity: Any
    smoothing: Any
    gain: tuple  # K
    compensate: bool  # NLGA compensation (else none)
    switch_on: Any
    amplitude: Any
    period: Any
    offset: Any
    initial_state: tuple
    sample_time: Any
    window_start: Any
    window_stop: Any
    noise_std: Any
    disturbance_std: Any
    filter: FilterConstants


def loop_constants(loop) -> LoopConstants:
    """Read a built :class:`jaxftc.ClosedLoop` (sawtooth reference, Stribeck or Coulomb-viscous
    friction, NLGA or no compensation: the benchmark scenario)."""
    cfg, p = loop.config, loop.params
    dt = np.dtype(np.asarray(p.sample_time).dtype)

    def s(v):
        return dt.type(np.asarray(v))

    if cfg.reference != "sawtooth":
        raise ValueError(f"baseline supports the sawtooth reference only, got {cfg.reference!r}")
    if cfg.friction_model not in ("stribeck", "coulomb_viscous"):
        raise ValueError(f"baseline supports static friction only, got {cfg.friction_model!r}")
    from jaxftc import compensators

    if cfg.plant.name != "cart_pole" or cfg.feedforward or np.isfinite(p.max_input):
        raise ValueError("baseline is the cart-pole loop without feedforward or saturation")
    if float(p.friction_offset) != 0.0:
        raise ValueError("baseline has no friction offset")
    sel = np.asarray(p.compensator)
    none, nlga = compensators.index("none"), compensators.index("nlga")
    if not (sel[none] == 1 or sel[nlga] == 1):
        raise ValueError("baseline supports the 'none' and 'nlga' compensators only")
    f = p.friction
    return LoopConstants(
        dtype=dt,
        n_steps=cfg.n_steps,
        substeps=cfg.substeps,
        friction_model=cfg.friction_model,
        plant=tuple(s(v) for v in p.plant),
        nominal=tuple(s(v) for v in p.nominal),
        coulomb=s(f.coulomb),
        static=s(f.static),
        viscous=s(f.viscous),
        stribeck_velocity=s(f.stribeck_velocity),
        smoothing=s(f.smoothing),
        gain=tuple(s(v) for v in np.asarray(p.gain)),
        compensate=bool(sel[nlga] == 1),
        switch_on=s(p.switch_on),
        amplitude=s(p.reference.amplitude),
        period=s(p.reference.period),
        offset=s(p.reference.offset),
        initial_state=tuple(s(v) for v in np.asarray(p.initial_state)),
        sample_time=s(p.sample_time),
        window_start=s(p.window_start),
        window_stop=s(p.window_stop),
        noise_std=np.asarray(p.noise_std, dt),
        disturbance_std=s(p.disturbance_std),
        filter=filter_constants(p.filter, float(np.asarray(p.sample_time)), dt),
    )


def realisation(traj):
    """The measurement noise ``(..., n, 4)`` and pivot torque ``(..., n)`` of recorded
    :class:`jaxftc.Trajectory` runs (``measured_state - state`` and ``disturbance``), to feed
    the baselines the realisation that jaxftc drew from its keys."""
    state = np.asarray(traj.state)
    return np.asarray(traj.measured_state) - state, np.asarray(traj.disturbance)


def _friction(c: LoopConstants, v, sign):
    if c.friction_model == "coulomb_viscous":
        return c.coulomb * sign(v) + c.viscous * v
    return (c.coulomb + (c.static - c.coulomb) * np.exp(-((v / c.stribeck_velocity) ** 2))) * sign(
        v
    ) + c.viscous * v


def _sign_fn(c: LoopConstants):
    if c.smoothing > 0:
        eps = c.smoothing
        return lambda v: np.tanh(v / eps)
    return np.sign


def numpy_closed_loop(c: LoopConstants, batch: int, noise_at, record: bool = False):
    """The closed loop on arrays of shape ``(batch,)``, one Python iteration per sample.

    Args:
        c: from :func:`loop_constants`.
        batch: number of runs side by side.
        noise_at: ``k -> (noise (4, batch), torque (batch,))``, the realisation at sample ``k``.
        record: also return the true state trajectory ``(n, 4, batch)`` and the applied
            control and friction estimate ``(n, batch)``.

    Returns:
        ``metrics`` (dict of ``(batch,)`` arrays: ``tracking_rmse``, ``friction_estimate_rmse``,
        ``control_effort``, ``max_abs_excursion``: the pole angle), and the recording if asked.
    """
    dt = c.dtype
    M, m, L, g = c.plant
    Mn, mn, Ln, _ = c.nominal
    k1_, k2_, k3_, k4_ = c.gain
    mL, Mm, mg = m * L, M + m, m * g
    inv_mn_sum = dt.type(1.0) / (Mn + mn)
    mnLn = mn * Ln
    sign = _sign_fn(c)
    h = c.sample_time / dt.type(c.substeps)
    half, sixth = dt.type(0.5) * h, h / dt.type(6.0)

    def rhs(x2, x3, x4, u, d):
        s, co = np.sin(x3), np.cos(x3)
        den = M + m * s * s
        a = (u - _friction(c, x2, sign)) / den
        w2 = x4 * x4
        dx2 = (mL * w2 * s - mg * s * co) / den + a - co * d / (den * L)
        dx4 = (Mm * g * s - mL * w2 * s * co) / (den * L) - co * a / L + Mm * d / (m * den * L * L)
        return x2, dx2, x4, dx4

    x = [np.full(batch, v, dt) for v in c.initial_state]
    filt = numpy_filter_init(c.filter, batch)
    zero = np.zeros(batch, dt)
    acc = dict(n=dt.type(0), track=zero, est=zero, ctrl=zero, angle=zero)
    times = np.arange(c.n_steps, dtype=dt) * c.sample_time
    rec = []
    m1 = np.full(batch, inv_mn_sum, dt)
    for k in range(c.n_steps):
        t = times[k]
        nz, d = noise_at(k)
        xm = [x[i] + nz[i] for i in range(4)]
        r = c.offset + c.amplitude * (t / c.period - np.floor(t / c.period))
        u = -(k1_ * (xm[0] - r) + k2_ * xm[1] + k3_ * xm[2] + k4_ * xm[3])
        f_nlga = -filt["fhat"]
        if c.compensate and t >= c.switch_on:
            u = u + f_nlga
        y = xm[1] + mnLn * xm[3] * np.cos(xm[2]) * inv_mn_sum
        filt_next = numpy_filter_update(c.filter, filt, y, m1, u * inv_mn_sum)
        if c.window_start <= t < c.window_stop:
            f_true = _friction(c, x[1], sign)
            acc["n"] += 1
            acc["track"] = acc["track"] + (x[0] - r) ** 2
            acc["est"] = acc["est"] + (f_nlga - f_true) ** 2
            acc["ctrl"] = acc["ctrl"] + u * u
            acc["angle"] = np.maximum(acc["angle"], np.abs(x[2]))
        if record:
            rec.append((np.stack(x), u, f_nlga))
        for _ in range(c.substeps):
            k1 = rhs(x[1], x[2], x[3], u, d)
            xa = [x[i] + half * k1[i] for i in range(4)]
            k2 = rhs(xa[1], xa[2], xa[3], u, d)
            xb = [x[i] + half * k2[i] for i in range(4)]
            k3 = rhs(xb[1], xb[2], xb[3], u, d)
            xc = [x[i] + h * k3[i] for i in range(4)]
            k4 = rhs(xc[1], xc[2], xc[3], u, d)
            x = [x[i] + sixth * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]) for i in range(4)]
        filt = filt_next
    n = max(acc["n"], 1)
    metrics = dict(
        tracking_rmse=np.sqrt(acc["track"] / n),
        friction_estimate_rmse=np.sqrt(acc["est"] / n),
        control_effort=np.sqrt(acc["ctrl"] / n),
        max_abs_excursion=acc["angle"],
    )
    if not record:
        return metrics
    state = np.stack([r_[0] for r_ in rec])
    return metrics, dict(
        state=state,
        control=np.stack([r_[1] for r_ in rec]),
        friction_estimate=np.stack([r_[2] for r_ in rec]),
    )


def noise_from_arrays(noise, torque):
    """``noise_at`` for :func:`numpy_closed_loop` from ``(batch, n, 4)`` and ``(batch, n)``."""
    noise_t = np.ascontiguousarray(np.transpose(noise, (1, 2, 0)))  # (n, 4, batch)
    torque_t = np.ascontiguousarray(torque.T)  # (n, batch)
    return lambda k: (noise_t[k], torque_t[k])


def noise_from_generator(c: LoopConstants, batch: int, seed: int = 0):
    """``noise_at`` drawing fresh NumPy (PCG64) normals per sample, as a NumPy user would."""
    rng = np.random.default_rng(seed)
    std = c.noise_std[:, None]

    def at(_k):
        nz = rng.standard_normal((4, batch), dtype=c.dtype) * std
        return nz, rng.standard_normal(batch, dtype=c.dtype) * c.disturbance_std

    return at


# -- the same loop with python-control ---------------------------------------------------------


class _ScalarLoop:
    """The sampled controller and filter on Python floats (float64), shared by both
    python-control constructions."""

    def __init__(self, c: LoopConstants):
        self.c = c
        self.M, self.m, self.L, self.g = (float(v) for v in c.plant)
        Mn, mn, Ln, _ = (float(v) for v in c.nominal)
        self.inv_mn_sum, self.mnLn = 1.0 / (Mn + mn), mn * Ln
        self.K = tuple(float(v) for v in c.gain)
        f = c.filter
        self.f = tuple(
            float(v)
            for v in (
                f.bandwidth,
                f.decay,
                f.gain,
                f.ramp_gain,
                f.growth,
                f.growth_integral,
                f.sample_time,
                f.max_covariance,
            )
        )
        self.fc, self.fs, self.fv = float(c.coulomb), float(c.static), float(c.viscous)
        self.vs, self.eps = float(c.stribeck_velocity), float(c.smoothing)
        self.stribeck = c.friction_model == "stribeck"
        self.compensate, self.switch_on = c.compensate, float(c.switch_on)
        self.amp, self.period, self.offset = float(c.amplitude), float(c.period), float(c.offset)

    def friction(self, v: float) -> float:
        sg = math.tanh(v / self.eps) if self.eps > 0 else (v > 0) - (v < 0)
        mag = self.fc
        if self.stribeck:
            mag += (self.fs - self.fc) * math.exp(-((v / self.vs) ** 2))
        return mag * sg + self.fv * v

    def plant_rhs(self, x, u: float, d: float):
        M, m, L, g = self.M, self.m, self.L, self.g
        _, x2, x3, x4 = x
        s, co = math.sin(x3), math.cos(x3)
        den = M + m * s * s
        a = (u - self.friction(x2)) / den
        dx2 = (m * L * x4 * x4 * s - m * g * s * co) / den + a - co * d / (den * L)
        dx4 = (
            ((M + m) * g * s - m * L * x4 * x4 * s * co) / (den * L)
            - co * a / L
            + (M + m) * d / (m * den * L * L)
        )
        return (x2, dx2, x4, dx4)

    def control(self, t: float, xm, fhat: float) -> float:
        r = self.offset + self.amp * (t / self.period - math.floor(t / self.period))
        k1, k2, k3, k4 = self.K
        u = -(k1 * (xm[0] - r) + k2 * xm[1] + k3 * xm[2] + k4 * xm[3])
        if self.compensate and t >= self.switch_on:
            u -= fhat
        return u

    def filter_update(self, fs, xm, u: float, first: bool):
        """``fs = (m1f, m2f, yf, P, fhat, y_prev, m1_prev, m2_prev)``."""
        y = xm[1] + self.mnLn * xm[3] * math.cos(xm[2]) * self.inv_mn_sum
        return python_filter_step(self.f, fs, y, self.inv_mn_sum, u * self.inv_mn_sum, first)


def python_control_discrete(c: LoopConstants, noise, torque):
    """One run as a single discrete-time ``control.nlsys`` (``dt = T_s``) of the whole
    sampled-data loop, simulated by one ``control.input_output_response`` call.

    The state is ``[x (4), filter (8), started]``; the inputs are the measurement noise (4) and
    the pivot torque (1) at each sample. The update function is the sampled controller and
    filter followed by the plant integrated over the sample by ``substeps`` RK4 steps with the
    input held (zero-order hold): python-control has no sampled-data interconnection of a
    continuous plant with a discrete controller, so the ZOH plant step lives in the update.

    Args:
        c: from :func:`loop_constants`.
        noise: ``(n, 4)``; torque: ``(n,)`` (one run of :func:`realisation`).

    Returns:
        ``(time (n,), state (n, 4), friction_estimate (n,))``: the state and the estimate in
        force at each sample before its update, as in :class:`jaxftc.Trajectory`.
    """
    import control

    sl = _ScalarLoop(c)
    h = float(c.sample_time) / c.substeps

    def update(t, w, inp, params):
        x = w[:4].tolist()
        fs = tuple(w[4:12].tolist())
        first = w[12] == 0.0
        nz = inp[:4].tolist()
        d = float(inp[4])
        xm = [x[i] + nz[i] for i in range(4)]
        u = sl.control(float(t), xm, fs[4])
        fs = sl.filter_update(fs, xm, u, first)
        for _ in range(c.substeps):
            k1 = sl.plant_rhs(x, u, d)
            k2 = sl.plant_rhs([x[i] + 0.5 * h * k1[i] for i in range(4)], u, d)
            k3 = sl.plant_rhs([x[i] + 0.5 * h * k2[i] for i in range(4)], u, d)
            k4 = sl.plant_rhs([x[i] + h * k3[i] for i in range(4)], u, d)
            x = [x[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]) for i in range(4)]
        return np.array(x + list(fs) + [1.0])

    sys = control.nlsys(
        update,
        None,
        inputs=["n1", "n2", "n3", "n4", "d"],
        states=13,
        dt=float(c.sample_time),
        name="cart_pole_loop",
    )
    n = c.n_steps
    times = np.arange(n) * float(c.sample_time)
    w0 = np.zeros(13)
    w0[:4] = [float(v) for v in c.initial_state]
    w0[7] = float(c.filter.initial_covariance)
    inputs = np.vstack([np.asarray(noise, np.float64).T, np.asarray(torque, np.float64)[None]])
    resp = control.input_output_response(sys, times, inputs, w0)
    states = np.asarray(resp.states)
    return times, states[:4].T, -states[8]


def python_control_continuous(
    c: LoopConstants, noise, torque, method: str = "RK45", rtol: float = 1e-6, atol=1e-9
):
    """One run with the plant as a continuous-time ``control.nlsys`` integrated by
    python-control (``scipy.integrate.solve_ivp``) over each sample with ``u_k`` and ``d_k``
    held (zero-order hold), and the sampled controller and filter stepped between samples.

    This is the most faithful construction to the sampled-data loop that python-control
    supports: the plant is simulated as the continuous system it is, by an adaptive solver,
    not by jaxftc's fixed-step RK4. It costs one ``input_output_response`` call per sample.
    Use smooth friction (``friction.smoothing > 0``): with ``sign(v)`` the adaptive solver
    shrinks its step at every velocity reversal and the run does not finish in useful time.

    Returns:
        As :func:`python_control_discrete`.
    """
    import control

    sl = _ScalarLoop(c)

    def rhs(t, x, inp, params):
        return np.array(sl.plant_rhs(x.tolist(), float(inp[0]), float(inp[1])))

    plant = control.nlsys(rhs, None, inputs=["u", "d"], states=4, name="cart_pole")
    n, ts = c.n_steps, float(c.sample_time)
    x = np.array([float(v) for v in c.initial_state])
    fs = (0.0, 0.0, 0.0, float(c.filter.initial_covariance), 0.0, 0.0, 0.0, 0.0)
    times = np.arange(n) * ts
    xs, fhats = np.empty((n, 4)), np.empty(n)
    kwargs = dict(method=method, rtol=rtol, atol=atol)
    for k in range(n):
        t = float(times[k])
        xm = (x + np.asarray(noise[k], np.float64)).tolist()
        u = sl.control(t, xm, fs[4])
        xs[k], fhats[k] = x, -fs[4]
        fs = sl.filter_update(fs, xm, u, k == 0)
        d = float(torque[k])
        resp = control.input_output_response(
            plant, np.array([t, t + ts]), np.array([[u, u], [d, d]]), x, solve_ivp_kwargs=kwargs
        )
        x = np.asarray(resp.states)[:, -1]
    return times, xs, fhats
