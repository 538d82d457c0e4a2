"""Linear extended state observer on the decoupled channel (docs/model.md, "Rival estimators").

Han's extended state observer with Gao's bandwidth parametrisation: the fault is an extra state
that the observer's model takes as constant, and both observer poles sit at ``-w_o``::

    d/dt yhat = M2 + M1 fhat + 2 w_o (y - yhat)
    d/dt fhat = (w_o^2 / M1) (y - yhat),        fhat(0) = 0,  yhat(0) = y(0)

Sources: J. Han, "From PID to active disturbance rejection control", IEEE Trans. Ind.
Electron. 56(3), 2009; Z. Gao, "Scaling and bandwidth-parameterization based controller
tuning", Proc. American Control Conf., 2003.

With ``e = y - yhat`` and ``eps = f - fhat`` the channel ``dy/dt = M1 f + M2`` gives, for
constant ``M1``::

    d/dt [e, eps] = A_e [e, eps] + [0, df/dt],     A_e = [[-2 w_o, M1], [-w_o^2 / M1, 0]]

whose characteristic polynomial is ``(s + w_o)^2``, so ``fhat/f = w_o^2 / (s + w_o)^2``.

Discretisation at the sample time ``T``. At sample ``k`` the observer is brought from ``t_{k-1}``
to ``t_k`` exactly, with ``M1`` and ``M2`` held at ``M1_{k-1}``, ``M2_{k-1}`` (zero-order hold, as
the input ``u`` is) and the output ``y`` linear between ``y_{k-1}`` and ``y_k`` (first-order hold:
``y`` is a state, it does not jump), as :mod:`jaxftc.adaptive_filter` brings its filters. Then
``dy/dt`` is constant over the sample, ``M1_{k-1} f_m + M2_{k-1}`` for the fault ``f_m`` that,
held, explains the sample's increment, and in the coordinates ``e = y - yhat``,
``eps = f_m - fhat`` the observer is homogeneous, ``d/dt [e, eps] = A_e [e, eps]``. So
``[e_k, eps_k] = expm(A_e T) [e_{k-1}, f_m - fhat_{k-1}]``, where ``A_e + w_o I`` is nilpotent
and ``expm(A_e T) = exp(-x) (I + (A_e + w_o I) T)``, ``x = w_o T``. With the residual
``r_k = y_k - y_{k-1} - T (M2_{k-1} + M1_{k-1} fhat_{k-1})`` (the increment of ``y`` that the
current estimate does not explain, ``= M1_{k-1} T (f_m - fhat_{k-1})``)::

    e_k    = exp(-x) ((1 - x) e_{k-1} + r_k)
    fhat_k = fhat_{k-1} + (w_o^2 T / M1_{k-1}) (g(x) r_k + exp(-x) e_{k-1}),
    g(x)   = (1 - (1 + x) exp(-x)) / x^2       (-> 1/2 as x -> 0)

Why this form: whenever ``M1 f + M2`` is constant over each sample (a constant fault, ``M1``
constant, any held ``M2``) the sampled observer *is* the continuous one at the samples, with
error transition exactly ``expm(A_e T)``: the double eigenvalue ``exp(-w_o T)``, stable for every
``w_o T > 0``, so gradient-based tuning can explore any bandwidth without the observer blowing
up, and the transient has the continuous shape, not only its poles. The textbook discrete ESOs
(prediction or current-estimator forms on the model ``[[1, T], [0, 1]]``, as in ``pyadrc``) place
the eigenvalues at ``exp(-w_o T)`` too but their transition is not ``expm(A_e T)``; they differ
from this one by ``O(w_o T)``. For smoothly varying ``M1``, ``M2`` and fault the
holds make the error ``O(T)``.

``M1`` changing between samples: the state is ``fhat``, not the total disturbance
``M1 fhat`` that ADRC carries. The observer's model is a constant fault, so at a change of
``M1`` ``fhat`` stays continuous and ``M1 fhat`` follows ``M1``: the observer is the continuous
one above with ``M1`` piecewise constant. (Carrying ``M1 fhat`` would make ``fhat`` jump by the
ratio of the ``M1`` values while the friction did not change.) ``M1`` must not vanish: the NLGA
design checks that the fault is visible in the output, ``M1 != 0``. The state holds the output
error ``e`` rather than ``yhat`` (the same information) so that float32 keeps ``e``'s digits when
``|y| >> |e|``.

Timing (:mod:`jaxftc.estimators.base`): the update at sample ``k`` uses ``y_k`` with the previous
sample's held ``M1``, ``M2`` and stores ``M1_k``, ``M2_k`` for the next one; the estimate it
leaves is ``fhat(t_k)``, which a controller uses at sample ``k + 1`` and holds over the sample
(the observer's own prediction: its model has a constant fault). Start: at the first sample
``yhat := y_0`` (no artificial initial output error) and ``fhat = 0``; so for a constant fault
and constant ``M1``, ``fhat(t_k) = f (1 - (1 + w_o t_k) exp(-w_o t_k))`` with ``t_k = k T``.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

from .base import Estimator, Gain


class ESOParams(NamedTuple):
    """Gain of the extended state observer."""

    observer_bandwidth: Array  # w_o > 0, rad/s: both error poles at -w_o


class ESOState(NamedTuple):
    """Observer after a sample: its output error and fault estimate at that sample, and the
    sample's output and inputs (``M1``, ``M2`` held over the next sample)."""

    output_error: Array  # e = y - yhat at the last sample, units of y
    fault_estimate: Array  # fhat at the last sample; the friction estimate is -fhat
    last_output: Array
    last_m1: Array  # 1 before the first sample (a placeholder that is never used)
    last_m2: Array
    started: Array  # 0 before the first sample, 1 after


class ESOCoefficients(NamedTuple):
    """Per-sample constants of the discretised observer (computed once per rollout)."""

    decay: Array  # exp(-w_o T)
    error_decay: Array  # exp(-w_o T) (1 - w_o T): e_{k-1}'s weight in e_k
    fault_gain: Array  # w_o^2 T, 1/s
    residual_gain: Array  # g(w_o T)
    sample_time: Array  # T, s


def _ramp_response(x: Array) -> Array:
    """``g(x) = (1 - (1 + x) exp(-x)) / x^2`` for ``x >= 0``, accurate and smooth through 0.

    The direct form cancels (``x^2/2`` from terms of size ``x``), so below ``x = 0.1`` the Taylor
    series is used, truncated where its next term is below float64's resolution.
    """
    small = x < 0.1
    safe = jnp.where(small, 1.0, x)
    direct = (-jnp.expm1(-safe) - safe * jnp.exp(-safe)) / safe**2
    # sum_{m>=2} (-1)^m (m - 1)/m! x^(m-2), m = 2..10
    coefficients = (1 / 2, -1 / 3, 1 / 8, -1 / 30, 1 / 144, -1 / 840, 1 / 5760, -1 / 45360)
    series = 1 / 403200
    for c in reversed(coefficients):
        series = c + x * series
    return jnp.where(small, series, direct)


@dataclasses.dataclass(frozen=True)
class ExtendedStateObserver(Estimator):
    """Linear extended state observer (Han; Gao 2003), exact over a sample (module docstring)."""

    divides_by_m1 = True

    name = "eso"
    color = "C1"
    doc = "linear extended state observer (Han; Gao 2003)"
    gains = (
        Gain(
            "observer_bandwidth",
            18.6,
            "rad/s",
            "observer bandwidth w_o: both error poles at -w_o, fhat/f = w_o^2/(s + w_o)^2 for "
            "constant M1 (Gao 2003). The default 18.6 rad/s puts that transfer's -3 dB bandwidth, "
            "w_o sqrt(sqrt(2) - 1) = 0.644 w_o, at about 12 rad/s: the NLGA filter's, whose "
            "fhat/f is about beta/(s + beta) with beta = 12",
        ),
    )
    Params = ESOParams

    def coefficients(self, params: ESOParams, sample_time: Array) -> ESOCoefficients:
        """Constants of the exact-over-a-sample discretisation at sample time ``T`` (s)."""
        w = params.observer_bandwidth
        x = w * sample_time
        decay = jnp.exp(-x)
        return ESOCoefficients(
            decay=decay,
            error_decay=decay * (1.0 - x),
            fault_gain=w * w * sample_time,
            residual_gain=_ramp_response(x),
            sample_time=jnp.asarray(sample_time, decay.dtype),
        )

    def init(self, params: ESOParams, coeffs: ESOCoefficients) -> ESOState:
        """State before the first sample: ``fhat = 0`` (and ``yhat := y_0`` at that sample)."""
        zero = jnp.zeros_like(coeffs.decay)
        return ESOState(zero, zero, zero, jnp.ones_like(zero), zero, zero)

    def update(
        self, state: ESOState, output: Array, m1: Array, m2: Array, coeffs: ESOCoefficients
    ) -> ESOState:
        """Bring the observer from the last sample to this one.

        Args:
            state: state after the last sample.
            output: measured decoupled output ``y_k`` (paper Eq. 13), m/s.
            m1: ``M1_k`` (paper Eq. 14), 1/kg; held over the next sample.
            m2: ``M2_k`` (paper Eq. 15) with the input applied over the next sample, m/s^2.
            coeffs: from :meth:`coefficients`.

        Returns:
            The state at this sample (``fhat(t_k)``, used at the next sample).
        """
        c, go = coeffs, state.started
        e, fhat = state.output_error, state.fault_estimate
        residual = (
            output - state.last_output - c.sample_time * (state.last_m2 + state.last_m1 * fhat)
        )
        # go = 0 at the first sample: yhat := y_0 (e = 0) and fhat stays 0.
        e_next = go * (c.error_decay * e + c.decay * residual)
        fhat_next = fhat + go * (c.fault_gain / state.last_m1) * (
            c.residual_gain * residual + c.decay * e
        )
        return ESOState(e_next, fhat_next, output, m1, m2, jnp.ones_like(go))

    def friction_estimate(self, state: ESOState) -> Array:
        """Friction force estimate ``F_hat = -fhat`` (N), held over the next sample."""
        return -state.fault_estimate
