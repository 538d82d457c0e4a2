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

Standard errors (:func:`covariance`): the Gauss-Newton form ``s^2 (J^T J)^-1`` assumes white
residuals, but in a closed-loop record the measurement noise is fed back through the
controller, so the residuals are coloured and that form is too small. The reported covariance is
the sandwich ``(J^T J)^-1 S (J^T J)^-1`` with ``S`` the Newey-West (Bartlett-kernel) long-run
covariance of the scores ``J_t e_t`` (``statsmodels``' ``S_hac_simple``), over as many lags as
the residuals stay correlated (:func:`hac_lags`). Both are reported.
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


PATIENCE = 3
"""Steps without a relative cost decrease of ``rtol`` after which a start has converged."""


@dataclass(frozen=True)
class Fit:
    """The result of :func:`fit`.

    Attributes:
        names: the fitted parameters' scenario names.
        values: the best start's values, ``(p,)``, in the scenario's units.
        covariance: the sandwich (Newey-West) covariance of ``values`` (module docstring).
        covariance_white: the Gauss-Newton form ``s^2 (J^T J)^-1``.
        lags: the Newey-West lags used.
        rmse: root mean square output error at ``values`` (the output's unit).
        relative_error: ``100 ||e|| / ||y_meas||``, %.
        iterations: solver steps taken.
        converged: the best start met the tolerance before ``max_steps``.
        interrupted: stopped by Ctrl-C (``values`` are the best so far).
        start_values: every start's final values, ``(starts, p)``; ``start_rmse`` their RMSE.
        history: ``(iteration, best rmse, best values)`` per iteration.
        residual: ``e`` at ``values``; ``simulated``: ``y_sim`` there.
        wall_time: seconds of :func:`fit`, compile included.
    """

    names: tuple[str, ...]
    values: np.ndarray
    covariance: np.ndarray
    covariance_white: np.ndarray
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
    wall_time: float = 0.0

    @property
    def std_errors(self) -> np.ndarray:
        return np.sqrt(np.diag(self.covariance))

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


def fit(
    loop: ClosedLoop,
    params: ParameterSet,
    measured,
    *,
    starts: int = 4,
    max_steps: int = 50,
    seed: int = 0,
    rtol: float = 1e-9,
    log: Callable[[str], None] | None = None,
    check_interrupt: Callable[[], None] | None = None,
) -> Fit:
    """Fit ``params`` of ``loop`` to the ``measured`` output (module docstring).

    Args:
        loop: the noise-free loop of the record (its ``n_steps`` = the record's samples).
        params: the fitted parameters (:func:`tuning.parameters.resolve` with
            ``identify=True``), starting at the scenario's values.
        measured: ``(n_steps,)`` the recorded output.
        starts: starting points (the scenario's values and ``starts - 1`` random ones,
            :func:`draw_starts`), solved side by side (``vmap``).
        max_steps: the most solver steps.
        seed: seed of the random starts.
        rtol: a start has converged when :data:`PATIENCE` steps in a row lowered its cost by
            less than ``rtol`` of itself (a rejected step lowers it by nothing).
        log: called with a progress line per iteration.
        check_interrupt: called between iterations; a ``KeyboardInterrupt`` it raises ends
            the fit with the best values so far (``Fit.interrupted``).
    """
    import equinox as eqx
    import optimistix as optx

    t0 = time.perf_counter()
    dtype = loop.params.sample_time.dtype
    y = jnp.asarray(measured, dtype)
    key = jax.random.key(0)  # the loop is noise free: the key draws nothing that matters
    tf = _Transform(params)
    starts_values = draw_starts(params, starts, seed)
    z0 = jnp.asarray(np.stack([tf.coordinates(v) for v in starts_values]), dtype)

    def residual(z, scale):
        # Scaled so that the cost starts at 1/2: the trust region's first radius then suits it.
        return (simulated_output(loop, params, tf.values(z), key) - y) / scale, None

    solver = optx.LevenbergMarquardt(rtol=rtol, atol=rtol)
    f_struct = jax.ShapeDtypeStruct(y.shape, dtype)
    opts, tags = {}, frozenset()
    init = eqx.filter_jit(
        eqx.filter_vmap(
            lambda z, a: solver.init(residual, z, a, opts, f_struct, None, tags),
            in_axes=(eqx.if_array(0), None),
        )
    )
    step = eqx.filter_jit(
        eqx.filter_vmap(
            lambda z, s, a: solver.step(residual, z, a, opts, s, tags),
            in_axes=(eqx.if_array(0), eqx.if_array(0), None),
        )
    )
    cost = eqx.filter_jit(
        eqx.filter_vmap(
            lambda z, a: jnp.sum(residual(z, a)[0] ** 2), in_axes=(eqx.if_array(0), None)
        )
    )
    one = jnp.ones((), dtype)
    scale = float(np.sqrt(np.asarray(cost(z0, one))[0])) or 1.0
    scale = jnp.asarray(scale, dtype)
    n = len(y)
    zs, states = z0, init(z0, scale)
    costs = np.asarray(cost(zs, scale))
    best = _best(costs)
    history = [(0, _rmse(costs[best], scale, n), np.asarray(tf.values(zs[best])))]
    converged = np.zeros(len(costs), bool)
    stalled = np.zeros(len(costs), int)
    interrupted = False
    iterations = 0
    for iterations in range(1, max_steps + 1):
        try:
            if check_interrupt is not None:
                check_interrupt()
        except KeyboardInterrupt:
            interrupted = True
            iterations -= 1
            break
        new_zs, states, _ = step(zs, states, scale)
        new_costs = np.asarray(cost(new_zs, scale))
        gain = (costs - new_costs) / np.maximum(costs, 1e-300)
        stalled = np.where(gain < rtol, stalled + 1, 0)
        converged = converged | (stalled >= PATIENCE)
        zs, costs = new_zs, new_costs
        best = _best(costs)
        values = np.asarray(tf.values(zs[best]))
        history.append((iterations, _rmse(costs[best], scale, n), values))
        if log is not None:
            text = ", ".join(f"{k} {v:.6g}" for k, v in zip(params.names, values, strict=True))
            log(
                f"identify: iteration {iterations}/{max_steps}: rms error "
                f"{history[-1][1]:.4g}, {text}"
            )
        if converged[best]:
            break
    values = np.asarray(tf.values(zs[best]), np.float64)
    vals = jnp.asarray(values, dtype)
    simulated = np.asarray(jax.jit(lambda v: simulated_output(loop, params, v, key))(vals))
    jac = np.asarray(
        jax.jit(jax.jacfwd(lambda v: simulated_output(loop, params, v, key)))(vals), np.float64
    )
    e = simulated - np.asarray(measured, np.float64)
    for name, column in zip(params.names, jac.T, strict=True):
        if not np.any(column != 0):
            raise ScenarioError(
                f"identify.params: {name!r} cannot be identified from this record: the "
                "simulated output does not depend on it"
            )
    sandwich, white, lags = covariance(jac, e)
    start_values = np.stack([np.asarray(tf.values(z)) for z in zs])
    return Fit(
        names=params.names,
        values=values,
        covariance=sandwich,
        covariance_white=white,
        lags=lags,
        rmse=float(np.sqrt(np.mean(e**2))),
        relative_error=float(100 * np.linalg.norm(e) / np.linalg.norm(measured)),
        iterations=iterations,
        converged=bool(converged[best]),
        interrupted=interrupted,
        start_values=start_values,
        start_rmse=np.array([_rmse(c, scale, n) for c in costs]),
        history=history,
        residual=e,
        simulated=simulated,
        wall_time=time.perf_counter() - t0,
    )


def _best(costs: np.ndarray) -> int:
    finite = np.where(np.isfinite(costs), costs, np.inf)
    return int(np.argmin(finite))


def _rmse(cost: float, scale: float, n: int) -> float:
    return float(math.sqrt(max(float(cost), 0.0)) * scale / math.sqrt(n))
