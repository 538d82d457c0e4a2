"""Output error: the parameters that make the simulated loop's output match the recorded one.

The loop is the one the record ran in (:func:`identification.fit_scenario`: the scenario's
controller driven by the recorded reference, or the plant driven by the recorded input), noise
free. The fit minimises the mean squared output error ``e = y_sim(theta) - y_meas`` by
Levenberg-Marquardt (``optimistix.LevenbergMarquardt``: a Gauss-Newton step damped by a trust
region, on the JAX residuals; its Jacobian is forward-mode through the whole rollout), from
several starts at once (``vmap``), keeping the best.

The solver works on unconstrained coordinates ``z``: a positive parameter is ``exp`` of a
logistic map of ``z`` between the logarithms of its bounds (log space, so steps are relative
changes, and the bounds hold without a projection: the MINUIT/lmfit convention); a parameter of
any sign (an offset) is ``z`` times its scale, or the logistic map between its bounds when it
has bounds.

Standard errors. The Gauss-Newton form ``s^2 (J^T J)^-1`` assumes white residuals, but in a
closed-loop record the measurement noise is fed back through the controller: the residuals are
coloured, and near every velocity reversal the noise-driven motion meets the friction's sign, a
nonlinear effect no residual-based formula sees. Three covariances are computed:

- ``white``, the Gauss-Newton form (too small: reported for comparison);
- ``sandwich`` (:func:`covariance`), ``(J^T J)^-1 S (J^T J)^-1`` with ``S`` the Newey-West
  (Bartlett-kernel) long-run covariance of the scores ``J_t e_t`` (``statsmodels``'
  ``S_hac_simple``) over as many lags as the residuals stay correlated (:func:`hac_lags`):
  right for coloured additive noise, still too small when the reversals dominate;
- ``bootstrap`` (:func:`bootstrap_covariance`, reported when the scenario has noise): a
  parametric bootstrap, linearised. The identified loop is simulated with the scenario's
  measurement noise for :data:`BOOTSTRAP` seeds, and each replicate's output deviation from the
  noise-free output is mapped to parameters by one Gauss-Newton step. It sees what the noise
  does in the loop, reversals included, at the cost of a rollout per replicate (not a refit);
  its calibration on known-truth records is measured in docs/identify.md.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from jaxftc import ClosedLoop, ScenarioError, rollout
from tuning.parameters import ParameterSet

START_SPREAD = 2.0
"""The random starts are drawn log-uniformly within ``[value / 2, value * 2]`` of the scenario's
value (positive parameters) or within ``+-`` its scale (others), inside the bounds."""


BOOTSTRAP = 32
"""Default replicates of the parametric bootstrap of the standard errors."""
BOOTSTRAP_SEED = 7919
"""Offset of the bootstrap's seeds from the fit's seed (its noise differs from any record's)."""
PATIENCE = 4
"""Steps without a relative cost decrease of ``rtol``, after a first one that had it, after
which a start has converged (the steps a trust region takes to shrink before its first
accepted step do not count)."""


@dataclass(frozen=True)
class Fit:
    """The result of :func:`fit`.

    Attributes:
        names: the fitted parameters' scenario names.
        values: the best start's values, ``(p,)``, in the scenario's units.
        covariance: the reported covariance of ``values``: the parametric bootstrap's where
            the loop has noise to draw, else the sandwich (``covariance_method`` says which).
        covariance_sandwich: the Newey-West sandwich (module docstring).
        covariance_white: the Gauss-Newton form ``s^2 (J^T J)^-1``.
        lags: the Newey-West lags used.
        rmse: root mean square output error at ``values`` (the output's unit).
        relative_error: ``100 ||e|| / ||y_meas||``, %.
        iterations: solver steps taken.
        converged: the best start met the tolerance before ``max_steps``.
        interrupted: stopped by Ctrl-C (``values`` are the best so far).
        start_values: every start's final values, ``(starts, p)``; ``start_rmse`` their RMSE.
        history: ``(iteration, best rmse, best values)`` per iteration.
        residual: ``e`` at ``values``; ``simulated``: ``y_sim`` there; ``jacobian``: its
            derivative ``(N, p)`` with respect to the values.
        wall_time: seconds of :func:`fit`, compile included; ``step_time``: the median
            seconds of one solver step after the first (which compiles).
    """

    names: tuple[str, ...]
    values: np.ndarray
    covariance: np.ndarray
    covariance_sandwich: np.ndarray
    covariance_white: np.ndarray
    covariance_method: str
    lags: int
    rmse: float
    relative_error: float
    iterations: int
    converged: bool
    interrupted: bool
    start_values: np.ndarray
    start_rmse: np.ndarray
    history: list = field(repr=False)
    residual: np.ndarray = field(repr=False)
    simulated: np.ndarray = field(repr=False)
    jacobian: np.ndarray = field(repr=False, default=None)
    wall_time: float = 0.0
    step_time: float = math.nan

    @property
    def std_errors(self) -> np.ndarray:
        return np.sqrt(np.diag(self.covariance))

    @property
    def std_errors_sandwich(self) -> np.ndarray:
        return np.sqrt(np.diag(self.covariance_sandwich))

    @property
    def std_errors_white(self) -> np.ndarray:
        return np.sqrt(np.diag(self.covariance_white))

    @property
    def correlation(self) -> np.ndarray:
        s = self.std_errors
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.covariance / np.outer(s, s)


class _Transform:
    """Unconstrained solver coordinates ``z`` <-> parameter values (module docstring)."""

    def __init__(self, params: ParameterSet):
        self.log = np.array([p.log for p in params.parameters])
        low = np.array([p.low for p in params.parameters])
        high = np.array([p.high for p in params.parameters])
        self.bounded = np.isfinite(low) & np.isfinite(high)
        with np.errstate(divide="ignore", invalid="ignore"):
            self.low = np.where(self.log, np.log(np.where(self.log, low, 1.0)), low)
            self.high = np.where(self.log, np.log(np.where(self.log, high, 1.0)), high)
        self.scale = np.maximum(np.abs(params.initial), 1.0)

    def values(self, z):
        width = jnp.asarray(np.where(self.bounded, self.high - self.low, 1.0))
        low = jnp.asarray(np.where(self.bounded, self.low, 0.0))
        inner = jnp.where(
            jnp.asarray(self.bounded), low + width * jax.nn.sigmoid(z), z * self.scale
        )
        return jnp.where(jnp.asarray(self.log), jnp.exp(inner), inner)

    def coordinates(self, values) -> np.ndarray:
        values = np.asarray(values, np.float64)
        inner = np.where(self.log, np.log(np.where(self.log, values, 1.0)), values)
        width = np.where(self.bounded, self.high - self.low, 1.0)
        u = np.clip((inner - np.where(self.bounded, self.low, 0.0)) / width, 1e-6, 1 - 1e-6)
        return np.where(self.bounded, np.log(u) - np.log1p(-u), inner / self.scale)


def draw_starts(params: ParameterSet, starts: int, seed: int) -> np.ndarray:
    """``(starts, p)`` starting values: the scenario's, then random ones (:data:`START_SPREAD`)
    inside the bounds."""
    rng = np.random.default_rng(seed)
    initial = params.initial
    out = [initial]
    for _ in range(starts - 1):
        u = rng.uniform(-1.0, 1.0, len(initial))
        row = []
        for p, x, ui in zip(params.parameters, initial, u, strict=True):
            v = x * START_SPREAD**ui if p.log else x + ui * max(abs(x), 1.0)
            row.append(float(np.clip(v, p.low, p.high)))
        out.append(np.array(row))
    return np.stack(out)


def simulated_output(loop: ClosedLoop, params: ParameterSet, values, key) -> jax.Array:
    """The tracked output of ``loop`` with ``params`` set to ``values``, ``(n_steps,)``."""
    traj, _ = rollout(params.apply(loop, values), key)
    return traj.output


def hac_lags(residual: np.ndarray) -> int:
    """Newey-West lags: twice the lag at which the residuals' autocorrelation first falls
    inside the white-noise band ``2 / sqrt(N)``, at least Newey and West's ``4 (N/100)^(2/9)``,
    at most ``N / 4``."""
    from statsmodels.tsa.stattools import acf

    n = len(residual)
    rule = int(math.floor(4 * (n / 100.0) ** (2.0 / 9.0)))
    rho = acf(residual, nlags=max(1, min(n // 4, 5000)), fft=True)
    inside = np.nonzero(np.abs(rho[1:]) < 2 / math.sqrt(n))[0]
    first = int(inside[0]) + 1 if inside.size else n // 4
    return int(min(max(2 * first, rule), n // 4))


def bootstrap_covariance(loop, params, values, simulated, jacobians, noise, replicates, seed):
    """Covariances ``(records, p, p)`` of the fitted ``values`` by a parametric bootstrap,
    linearised: the recorded loop is simulated at each record's ``values`` with the noise
    ``(state_std, disturbance_std)`` of ``replicates`` seeds, and each replicate's output
    deviation from the noise-free ``simulated`` output is mapped to parameters by one
    Gauss-Newton step, ``pinv(J) (y_b - y_sim)`` (module docstring)."""
    dtype = loop.params.sample_time.dtype
    state_std, disturbance_std = noise
    noisy = loop.replace(
        noise_std=jnp.asarray(state_std, dtype),
        disturbance_std=jnp.asarray(disturbance_std, dtype),
    )
    plant = loop.config.plant
    n = plant.n_states

    def measured_output(v, key):
        traj, _ = rollout(params.apply(noisy, v), key)
        return plant.tracked_output(tuple(traj.measured_state[:, j] for j in range(n)))

    keys = jax.random.split(jax.random.key(seed + BOOTSTRAP_SEED), replicates)
    runs = jax.jit(jax.vmap(measured_output, in_axes=(None, 0)))
    out = []
    for r in range(values.shape[0]):
        d = np.asarray(runs(values[r], keys), np.float64) - simulated[r][None]
        delta = d @ np.linalg.pinv(jacobians[r]).T
        out.append(np.atleast_2d(np.cov(delta, rowvar=False)))
    return np.stack(out)


def covariance(jacobian: np.ndarray, residual: np.ndarray, lags: int | None = None):
    """``(sandwich, white, lags)`` covariances of least-squares estimates whose residuals are
    ``residual`` and whose output Jacobian is ``jacobian`` ``(N, p)`` (module docstring)."""
    from statsmodels.stats.sandwich_covariance import S_hac_simple

    n, p = jacobian.shape
    lags = hac_lags(residual) if lags is None else lags
    bread = np.linalg.pinv(jacobian.T @ jacobian)
    meat = S_hac_simple(jacobian * residual[:, None], nlags=lags)
    white = bread * float(residual @ residual) / max(n - p, 1)
    return bread @ meat @ bread, white, lags


def fit(loop: ClosedLoop, params: ParameterSet, measured, **options) -> Fit:
    """Fit ``params`` of ``loop`` to the ``measured`` output ``(n_steps,)``: :func:`fit_many`
    of one record."""
    return fit_many(loop, params, np.asarray(measured)[None], **options)[0]


def fit_many(
    loop: ClosedLoop,
    params: ParameterSet,
    measured,
    *,
    starts: int = 4,
    max_steps: int = 50,
    seed: int = 0,
    rtol: float = 1e-6,
    noise: tuple | None = None,
    bootstrap: int = BOOTSTRAP,
    log: Callable[[str], None] | None = None,
    check_interrupt: Callable[[], None] | None = None,
) -> list[Fit]:
    """Fit ``params`` of ``loop`` to each of the ``measured`` outputs (module docstring): the
    records of one loop that differ only in their measured output (repeated runs), every
    start of every record solved side by side in one program.

    Args:
        loop: the noise-free loop of the record (its ``n_steps`` = the record's samples).
        params: the fitted parameters (:func:`tuning.parameters.resolve` with
            ``identify=True``), starting at the scenario's values.
        measured: ``(records, n_steps)`` the recorded outputs.
        starts: starting points per record (the scenario's values and ``starts - 1`` random
            ones, :func:`draw_starts`), solved side by side (``vmap``).
        max_steps: the most solver steps.
        seed: seed of the random starts.
        rtol: a start has converged when an accepted step changed its coordinates and its
            residuals by less than ``rtol`` of themselves (optimistix's Cauchy criterion), or
            :data:`PATIENCE` steps in a row lowered its cost by less than ``rtol`` of itself
            after one that lowered it by more.
        noise: ``(state_std, disturbance_std)`` of the recorded loop (the scenario's), for
            the parametric bootstrap (:func:`bootstrap_covariance`); ``None`` or zero: none.
        bootstrap: replicates of the parametric bootstrap (0: the sandwich is reported).
        log: called with a progress line per iteration.
        check_interrupt: called between iterations; a ``KeyboardInterrupt`` it raises ends
            the fit with the best values so far (``Fit.interrupted``).

    Returns:
        One :class:`Fit` per record.
    """
    import equinox as eqx
    import optimistix as optx

    t0 = time.perf_counter()
    dtype = loop.params.sample_time.dtype
    measured = np.asarray(measured, np.float64)
    records, n = measured.shape
    ys = jnp.asarray(measured, dtype)
    key = jax.random.key(0)  # the loop is noise free: the key draws nothing that matters
    tf = _Transform(params)
    starts_values = draw_starts(params, starts, seed)
    z_start = np.stack([tf.coordinates(v) for v in starts_values])
    z0 = jnp.asarray(np.tile(z_start, (records, 1)), dtype)  # row = record * starts + start
    owner = jnp.repeat(jnp.arange(records), starts)

    def residual(z, args):
        # Scaled so that each cost starts near 1/2: the trust region's first radius suits it.
        scale, i = args
        return (simulated_output(loop, params, tf.values(z), key) - ys[i]) / scale, None

    solver = optx.LevenbergMarquardt(rtol=rtol, atol=rtol)
    f_struct = jax.ShapeDtypeStruct((n,), dtype)
    opts, tags = {}, frozenset()
    rows = eqx.if_array(0)
    init = eqx.filter_jit(
        eqx.filter_vmap(lambda z, a: solver.init(residual, z, a, opts, f_struct, None, tags))
    )
    step = eqx.filter_jit(
        eqx.filter_vmap(
            lambda z, s, a: solver.step(residual, z, a, opts, s, tags), in_axes=(rows, rows, rows)
        )
    )
    cost = eqx.filter_jit(eqx.filter_vmap(lambda z, a: jnp.sum(residual(z, a)[0] ** 2)))
    first = np.sqrt(np.asarray(cost(z0, (jnp.ones(len(owner), dtype), owner))))
    scales = np.repeat(np.where(first[::starts] > 0, first[::starts], 1.0), starts)
    args = (jnp.asarray(scales, dtype), owner)
    zs, states = z0, init(z0, args)
    costs = np.asarray(cost(zs, args))

    def best_rows():
        finite = np.where(np.isfinite(costs), costs, np.inf).reshape(records, starts)
        return np.argmin(finite, axis=1) + starts * np.arange(records)

    def rmse_of(rows_):
        return np.sqrt(np.maximum(costs[rows_], 0.0)) * scales[rows_] / math.sqrt(n)

    best = best_rows()
    history = [
        [(0, float(rmse_of(best)[r]), np.asarray(tf.values(zs[best[r]])))] for r in range(records)
    ]
    converged = np.zeros(len(costs), bool)
    stalled = np.zeros(len(costs), int)
    improved = np.zeros(len(costs), bool)
    interrupted = False
    iterations = 0
    step_times: list[float] = []
    for iterations in range(1, max_steps + 1):
        try:
            if check_interrupt is not None:
                check_interrupt()
        except KeyboardInterrupt:
            interrupted = True
            iterations -= 1
            break
        tic = time.perf_counter()
        new_zs, states, _ = step(zs, states, args)
        # The solver keeps the residuals of the point it returns: no second rollout per step.
        new_costs = np.sum(np.asarray(states.f_info.residual, np.float64) ** 2, axis=1)
        step_times.append(time.perf_counter() - tic)
        gain = (costs - new_costs) / np.maximum(costs, 1e-300)
        improved = improved | (gain >= rtol)
        stalled = np.where(gain < rtol, stalled + 1, 0)
        converged = converged | np.asarray(states.terminate) | (improved & (stalled >= PATIENCE))
        zs, costs = new_zs, new_costs
        best = best_rows()
        errors = rmse_of(best)
        for r in range(records):
            history[r].append((iterations, float(errors[r]), np.asarray(tf.values(zs[best[r]]))))
        if log is not None:
            if records == 1:
                values = history[0][-1][2]
                text = ", ".join(f"{k} {v:.6g}" for k, v in zip(params.names, values, strict=True))
            else:
                text = f"{int(np.sum(converged[best]))}/{records} records converged"
            log(
                f"identify: iteration {iterations}/{max_steps}: rms error "
                f"{errors.max():.4g}, {text}"
            )
        if np.all(converged[best]):
            break
    values = np.asarray(jax.vmap(tf.values)(zs[best]), np.float64)
    vals = jnp.asarray(values, dtype)

    def simulate(v):
        return simulated_output(loop, params, v, key)

    def value_and_jacobian(v):  # one forward pass: the output and its p tangents
        eye = jnp.eye(v.shape[0], dtype=v.dtype)
        y, tangents = jax.vmap(lambda t: jax.jvp(simulate, (v,), (t,)), out_axes=(None, 0))(eye)
        return y, tangents.T

    simulated, jacobians = jax.jit(jax.vmap(value_and_jacobian))(vals)
    simulated = np.asarray(simulated, np.float64)
    jacobians = np.asarray(jacobians, np.float64)
    boot = None
    if bootstrap and noise is not None and (np.any(np.asarray(noise[0]) > 0) or noise[1] > 0):
        boot = bootstrap_covariance(
            loop, params, vals, simulated, jacobians, noise, bootstrap, seed
        )
    wall = time.perf_counter() - t0
    out = []
    all_starts = np.asarray(jax.vmap(tf.values)(zs), np.float64).reshape(records, starts, -1)
    start_rmse = (np.sqrt(np.maximum(costs, 0.0)) * scales / math.sqrt(n)).reshape(records, starts)
    for r in range(records):
        jac = jacobians[r]
        e = simulated[r] - measured[r]
        for name, column in zip(params.names, jac.T, strict=True):
            if not np.any(column != 0):
                raise ScenarioError(
                    f"identify.params: {name!r} cannot be identified from this record: the "
                    "simulated output does not depend on it"
                )
        sandwich, white, lags = covariance(jac, e)
        out.append(
            Fit(
                names=params.names,
                values=values[r],
                covariance=sandwich if boot is None else boot[r],
                covariance_sandwich=sandwich,
                covariance_white=white,
                covariance_method="sandwich" if boot is None else f"bootstrap ({bootstrap})",
                lags=lags,
                rmse=float(np.sqrt(np.mean(e**2))),
                relative_error=float(100 * np.linalg.norm(e) / np.linalg.norm(measured[r])),
                iterations=iterations,
                converged=bool(converged[best[r]]),
                interrupted=interrupted,
                start_values=all_starts[r],
                start_rmse=start_rmse[r],
                history=history[r],
                residual=e,
                simulated=simulated[r],
                jacobian=jac,
                wall_time=wall,
                step_time=float(np.median(step_times[1:])) if len(step_times) > 1 else math.nan,
            )
        )
    return out
