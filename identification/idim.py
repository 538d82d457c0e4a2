"""Inverse-dynamic-model least squares (IDIM-LS) of a one-axis drive from a recorded run.

The classic method of the EMPS benchmark (A. Janot, M. Gautier, M. Brunot, "Data set and
reference models of EMPS", Workshop on Nonlinear System Identification Benchmarks, Eindhoven,
2019): the inverse dynamic model of a prismatic (or rotary) axis is linear in its parameters,

    force = M q'' + Fv q' + Fc sign(q') + F_off

so with the position ``q`` measured and the applied ``force`` recorded, the parameters are the
least-squares solution of ``W theta = f`` over the samples of the run, where the regressors ``W``
(columns ``q''``, ``q'``, ``sign(q')``, ``1``) come from the position by

1. a zero-phase Butterworth low-pass (order ``order``, cutoff ``cutoff`` Hz, forward-backward),
2. central differences twice (``q'`` and ``q''``),

and the force goes through the same low-pass ("parallel filtering": the regressors and the
force then see the same filter), the ends of the run are dropped (the filter's edge transients)
and the rows decimated (the low-pass already band-limits, so no further filter is needed).

The derivatives of a noisy position carry amplified noise into the regressors: IDIM-LS is an
errors-in-variables estimate and its values are biased when the position is noisy (the inertia
term most: ``q''`` amplifies the noise by the square of the cutoff), unlike an output-error fit.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import scipy.signal

from jaxftc.fields import ScenarioError

COLUMNS = ("mass", "viscous", "coulomb", "offset")
"""The regressor columns IDIM-LS can fit, in their order in the result."""

FRICTION_KEYS = {
    "viscous": "friction.viscous",
    "coulomb": "friction.coulomb",
    "offset": "friction.offset",
}
"""Scenario key of each friction column (the mass column's key is the caller's ``mass_key``)."""

MARGIN_SETTLINGS = 5
"""The default ``margin``: this many settling times of the low-pass, at each end of the run."""

SETTLING_TOLERANCE = 0.01
"""A low-pass has settled when its step response stays within this fraction of its final value."""

STILL_TOLERANCE = 1e-9
"""The axis never moves when its filtered position varies by less than this fraction of it."""

CONSTANT_SPEED_TOLERANCE = 1e-6
"""The axis never accelerates when its speed varies by less than this fraction of it."""

RANK_TOLERANCE = 1e-8
"""``W`` (unit-norm columns) is rank-deficient below this ratio of singular values. The filter's
edge transients leave exactly dependent columns (a run at constant acceleration: ``q''`` and
``1``) dependent only to about 1e-10; a usable record is far from it (the EMPS-like runs of the
tests: 0.3)."""


@dataclass(frozen=True)
class IdimResult:
    """The IDIM-LS estimate and what it was computed from.

    Attributes:
        names: scenario key of each parameter, e.g. ``("plant.mass", "friction.viscous", ...)``.
        values: ``(p,)`` estimates, in the units of the keys (kg, N s/m, N, N).
        std_errors: ``(p,)`` ordinary-least-squares standard errors of ``values``.
        correlation: ``(p, p)`` correlation matrix of the estimates.
        residual_rms: root mean square of the force residual ``f - W theta``, N.
        relative_error: ``100 ||f - W theta|| / ||f||``, %.
        n_samples: ``m``, the rows used (after margins and decimation).
        regressors: ``(m, p)`` the regressor matrix ``W``, columns in the order of ``names``.
        force: ``(m,)`` the (filtered, with ``parallel``) force at the rows used, N.
        velocity: ``(m,)`` the filtered ``q'`` at the rows used, m/s (rad/s for a rotary axis).
        acceleration: ``(m,)`` the filtered ``q''`` at the rows used.
        settings: the resolved settings (``order``, ``cutoff``, ``decimate``, ``margin``,
            ``parallel``, ``columns``, ``mass_key``).
    """

    names: tuple[str, ...]
    values: np.ndarray
    std_errors: np.ndarray
    correlation: np.ndarray
    residual_rms: float
    relative_error: float
    n_samples: int
    regressors: np.ndarray
    force: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    settings: dict[str, Any] = field(default_factory=dict)

    def value(self, name: str) -> float:
        """The estimate of one parameter by its scenario key (``KeyError`` if not fitted)."""
        return float(self.values[self.names.index(name)])

    def friction_points(self) -> tuple[np.ndarray, np.ndarray]:
        """The "IDIM points" of a friction plot: ``(q', force - M q'')`` at the rows used.

        The measured force less the identified inertia term is the friction (plus offset) the
        axis felt at each sample, to scatter behind the identified friction curve. Without a
        mass column the force is returned as it is.
        """
        columns = self.settings["columns"]
        if "mass" not in columns:
            return self.velocity.copy(), self.force.copy()
        mass = self.values[columns.index("mass")]
        return self.velocity.copy(), self.force - mass * self.acceleration


class LeastSquares(NamedTuple):
    """An ordinary-least-squares fit ``f = W theta + r``."""

    values: np.ndarray  # (p,) theta
    std_errors: np.ndarray  # (p,) sqrt(diag(s^2 (W^T W)^-1)), s^2 = ||r||^2 / (m - p)
    correlation: np.ndarray  # (p, p)
    residual: np.ndarray  # (m,) f - W theta
    rank: int  # numerical rank of W (columns scaled to unit norm)


def least_squares(regressors: np.ndarray, force: np.ndarray) -> LeastSquares:
    """Ordinary least squares with its standard errors and correlation.

    The columns are scaled to unit norm before the solve (they differ by orders of magnitude:
    ``q''``, ``q'``, ``sign(q')``, ``1``), which leaves the solution unchanged and makes the
    rank test meaningful.

    Args:
        regressors: ``(m, p)`` the matrix ``W``, ``m > p``, no zero column.
        force: ``(m,)`` the measured ``f``.

    Returns:
        The fit (``rank``: singular values of the scaled ``W`` above :data:`RANK_TOLERANCE`
        times the largest); ``std_errors`` and ``correlation`` assume white residuals of
        constant variance ``s^2 = ||r||^2 / (m - p)``: ``cov = s^2 (W^T W)^-1``.
    """
    w = np.asarray(regressors, dtype=float)
    f = np.asarray(force, dtype=float)
    m, p = w.shape
    scale = np.linalg.norm(w, axis=0)
    scaled = w / scale
    theta_scaled, _, rank, _ = np.linalg.lstsq(scaled, f, rcond=RANK_TOLERANCE)
    values = theta_scaled / scale
    residual = f - w @ values
    dof = m - p
    variance = float(residual @ residual) / dof if dof > 0 else math.nan
    # (W^T W)^-1 = D^-1 (Ws^T Ws)^-1 D^-1 with Ws = W D^-1, through the SVD of Ws.
    _, singular, vt = np.linalg.svd(scaled, full_matrices=False)
    inverse_scaled = (vt.T / singular**2) @ vt
    covariance = variance * inverse_scaled / np.outer(scale, scale)
    std_errors = np.sqrt(np.diag(covariance))
    correlation = covariance / np.outer(std_errors, std_errors)
    return LeastSquares(values, std_errors, correlation, residual, int(rank))


def settling_samples(order: int, cutoff: float, sample_time: float) -> int:
    """Samples until the low-pass's step response stays within :data:`SETTLING_TOLERANCE`.

    Args:
        order: Butterworth order.
        cutoff: cutoff frequency, Hz (below the Nyquist frequency).
        sample_time: s.
    """
    sos = scipy.signal.butter(order, cutoff, fs=1.0 / sample_time, output="sos")
    # Long enough for the slowest pole: 50 time constants of the cutoff.
    length = max(64, int(50.0 / (2.0 * math.pi * cutoff * sample_time)))
    step = scipy.signal.sosfilt(sos, np.ones(length))
    outside = np.flatnonzero(np.abs(step - 1.0) > SETTLING_TOLERANCE)
    return int(outside[-1]) + 1 if outside.size else 0


def idim(
    record,
    *,
    columns: Sequence[str] = COLUMNS,
    order: int = 4,
    cutoff: float = 100.0,
    decimate: int = 10,
    margin: int | None = None,
    parallel: bool = True,
    mass_key: str = "plant.mass",
) -> IdimResult:
    """IDIM-LS estimate of inertia and friction from a recorded run.

    Args:
        record: a run with ``output`` ``(N,)`` the measured position (m or rad), ``input``
            ``(N,)`` the applied force (N or N m; ``None`` is refused) and ``sample_time`` (s),
            sampled uniformly.
        columns: the regressors to fit, a subset of :data:`COLUMNS` (``"mass"``: ``q''``,
            ``"viscous"``: ``q'``, ``"coulomb"``: ``sign(q')``, exactly 0 where ``q' == 0``,
            ``"offset"``: 1), fitted in the order of :data:`COLUMNS`.
        order: order of the Butterworth low-pass (applied forward-backward: twice the order,
            zero phase).
        cutoff: cutoff frequency of the low-pass, Hz, below the Nyquist frequency.
        decimate: keep every ``decimate``-th row.
        margin: samples dropped at each end; ``None``: :data:`MARGIN_SETTLINGS` settling times
            of the low-pass (:func:`settling_samples`).
        parallel: filter the force with the same low-pass as the position.
        mass_key: scenario key of the inertia parameter (``"plant.mass"`` for the linear axis).

    Returns:
        The estimate, with the regressors and force it was fitted on.

    Raises:
        ScenarioError: a bad setting or a record that cannot identify the columns; one line
            naming the field, the value and the rule.
    """
    columns = _check_columns(columns)
    order = _check_int("identify.order", order, 1)
    decimate = _check_int("identify.decimate", decimate, 1)
    if not isinstance(parallel, bool):
        raise ScenarioError(f"identify.parallel = {parallel!r}: must be true or false")
    position, force, sample_time = _check_record(record)
    nyquist = 0.5 / sample_time
    if isinstance(cutoff, bool) or not isinstance(cutoff, numbers.Real) or not cutoff > 0:
        raise ScenarioError(f"identify.cutoff = {cutoff!r}: must be a number > 0 (Hz)")
    if not cutoff < nyquist:
        raise ScenarioError(
            f"identify.cutoff = {cutoff!r}: must be below the Nyquist frequency "
            f"{nyquist:g} Hz of the record"
        )
    cutoff = float(cutoff)
    if margin is None:
        margin = MARGIN_SETTLINGS * settling_samples(order, cutoff, sample_time)
    margin = _check_int("identify.margin", margin, 0)

    n = position.size
    rows = np.arange(margin, n - margin, decimate)
    if rows.size < len(columns) + 1:
        raise ScenarioError(
            f"identify.margin = {margin}: leaves {rows.size} rows of the {n}-sample record "
            f"(decimate = {decimate}); needs at least {len(columns) + 1} "
            f"(parameters + 1)"
        )

    sos = scipy.signal.butter(order, cutoff, fs=1.0 / sample_time, output="sos")
    padlen = 3 * (2 * len(sos) + 1)
    if n <= padlen:
        raise ScenarioError(
            f"record.output: {n} samples is too short for the order-{order} low-pass "
            f"(needs more than {padlen})"
        )
    q = scipy.signal.sosfiltfilt(sos, position)
    velocity = np.gradient(q, sample_time)
    acceleration = np.gradient(velocity, sample_time)
    if parallel:
        force = scipy.signal.sosfiltfilt(sos, force)

    velocity, acceleration, force = velocity[rows], acceleration[rows], force[rows]
    _check_identifiable(columns, q[rows], velocity)
    regressor = {
        "mass": acceleration,
        "viscous": velocity,
        "coulomb": np.sign(velocity),
        "offset": np.ones_like(velocity),
    }
    w = np.stack([regressor[c] for c in columns], axis=1)
    fit = least_squares(w, force)
    if fit.rank < len(columns):
        raise ScenarioError(
            f"identify.columns = {list(columns)}: the regressors are rank-deficient on this "
            f"record (rank {fit.rank} < {len(columns)} parameters; "
            f"nearly dependent: {', '.join(_dependent(columns, w))})"
        )

    names = tuple(mass_key if c == "mass" else FRICTION_KEYS[c] for c in columns)
    residual = fit.residual
    return IdimResult(
        names=names,
        values=fit.values,
        std_errors=fit.std_errors,
        correlation=fit.correlation,
        residual_rms=float(np.sqrt(np.mean(residual**2))),
        relative_error=float(100.0 * np.linalg.norm(residual) / np.linalg.norm(force)),
        n_samples=int(rows.size),
        regressors=w,
        force=force,
        velocity=velocity,
        acceleration=acceleration,
        settings=dict(
            order=order,
            cutoff=cutoff,
            decimate=decimate,
            margin=margin,
            parallel=parallel,
            columns=columns,
            mass_key=mass_key,
        ),
    )


def _check_columns(columns) -> tuple[str, ...]:
    if isinstance(columns, str) or not isinstance(columns, Sequence) or not columns:
        raise ScenarioError(
            f"identify.columns = {columns!r}: must be a non-empty list of {', '.join(COLUMNS)}"
        )
    for c in columns:
        if c not in COLUMNS:
            raise ScenarioError(
                f"identify.columns: unknown column {c!r} (allowed: {', '.join(COLUMNS)})"
            )
    if len(set(columns)) != len(columns):
        raise ScenarioError(f"identify.columns = {list(columns)}: a column is repeated")
    return tuple(c for c in COLUMNS if c in columns)


def _check_int(name: str, value, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
        raise ScenarioError(f"{name} = {value!r}: must be an integer >= {low}")
    return int(value)


def _check_record(record) -> tuple[np.ndarray, np.ndarray, float]:
    if getattr(record, "input", None) is None:
        raise ScenarioError("record.input = None: idim needs the record's input (the force)")
    position = np.asarray(record.output, dtype=float)
    force = np.asarray(record.input, dtype=float)
    if position.ndim != 1 or force.shape != position.shape:
        raise ScenarioError(
            f"record.input: shape {force.shape} must match the output's {position.shape} "
            "(one value per sample)"
        )
    for name, x in (("output", position), ("input", force)):
        if not np.all(np.isfinite(x)):
            raise ScenarioError(f"record.{name}: contains non-finite values")
    sample_time = record.sample_time
    if isinstance(sample_time, bool) or not (
        isinstance(sample_time, numbers.Real) and math.isfinite(sample_time) and sample_time > 0
    ):
        raise ScenarioError(f"record.sample_time = {sample_time!r}: must be a number > 0 (s)")
    return position, force, float(sample_time)


def _check_identifiable(
    columns: tuple[str, ...], position: np.ndarray, velocity: np.ndarray
) -> None:
    """Refuse the records that cannot identify a column, with the reason in the domain.

    ``position`` and ``velocity`` are the filtered ``q`` and ``q'`` at the rows used. A still
    axis, or one at constant speed, leaves rounding noise in the derivatives rather than exact
    zeros, hence the relative tests.
    """
    field_ = f"identify.columns = {list(columns)}"
    still = np.ptp(position) <= STILL_TOLERANCE * np.max(np.abs(position))
    for c in ("viscous", "coulomb"):
        if c in columns and still:
            raise ScenarioError(
                f"{field_}: the record never moves (the position is constant at the rows "
                f"used), so {c!r} cannot be identified"
            )
    if "mass" in columns:
        if still or np.ptp(velocity) <= CONSTANT_SPEED_TOLERANCE * np.max(np.abs(velocity)):
            raise ScenarioError(
                f"{field_}: the record never accelerates (q' is constant at the rows used), "
                "so 'mass' cannot be identified"
            )
    if "coulomb" in columns and "offset" in columns:
        sign = np.sign(velocity)
        if np.all(sign == sign[0]):
            raise ScenarioError(
                f"{field_}: the record never reverses (sign(q') is constant at the rows "
                "used), so 'coulomb' and 'offset' cannot be told apart; drop one"
            )


def _dependent(columns: tuple[str, ...], w: np.ndarray) -> list[str]:
    """The columns in the near-null direction of ``W`` (unit-norm columns)."""
    scaled = w / np.linalg.norm(w, axis=0)
    null = np.linalg.svd(scaled)[2][-1]
    weight = np.abs(null) / np.abs(null).max()
    return [c for c, x in zip(columns, weight, strict=True) if x > 0.1]
