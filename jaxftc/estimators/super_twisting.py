"""Super-twisting sliding-mode observer (docs/model.md, "Rival estimators": ``super_twisting``).

Levant's super-twisting algorithm as an observer of the channel ``dy/dt = M1 f + M2`` (Davila,
Fridman, Levant 2005, IEEE TAC 50(11); Levant 1998, Automatica 34(3))::

    e = y - y_hat
    d/dt y_hat = M2 + k1 phi1(e) + nu,     phi1(e) = |e|^{1/2} sgn(e)
    d/dt nu    = k2 phi2(e),               phi2(e) = sgn(e)
    f_hat = nu / M1                        (the friction estimate is F_hat = -f_hat)

The errors ``e`` and ``sigma = M1 f - nu`` obey ``e' = -k1 phi1(e) + sigma``,
``sigma' = d(M1 f)/dt - k2 phi2(e)``: they reach ``e = sigma = 0`` in finite time and stay there
if ``|d(M1 f)/dt| <= L`` and ``k1 = 1.5 sqrt(L)``, ``k2 = 1.1 L`` (Levant's rule; Seeber & Horn
2017, Automatica 84, prove this setting converges). ``L`` is the one gain.

Smoothing (``smoothing`` ``eps``, for gradients): ``phi2(e) = tanh(e / eps)`` and
``phi1(e) = e (e^2 + eps^2)^{-1/4}``, both analytic for ``eps > 0`` and exact as ``eps -> 0``
(``eps = 0`` uses the exact ``sgn``, whose gradient in ``e`` is 0 almost everywhere). Inside the
boundary layer ``|e| << eps`` both are linear, ``phi1 ~ e / sqrt(eps)``, ``phi2 ~ e / eps``,
so the observer is there the linear ESO ``s^2 + 1.5 sqrt(L / eps) s + 1.1 L / eps`` (damping
``1.5 / (2 sqrt(1.1)) = 0.72``); ``sqrt(|e|) tanh(e / eps)`` would instead lose the ``k1`` term's
damping near ``e = 0`` and, written plainly, its gradient at ``e = 0`` is ``inf * 0``.

Discretisation at the sample time ``T``: the observer is driven by the sampled error ``e_k``
and the inputs ``M2_k`` held over the sample (zero-order hold), and integrated over
``[t_k, t_{k+1}]`` exactly with them frozen: ``nu`` rises linearly, so::

    nu_{k+1}    = nu_k + T k2 phi2(e_k)
    y_hat_{k+1} = y_hat_k + T (M2_k + k1 phi1(e_k) + nu_k) + (T^2 / 2) k2 phi2(e_k)

This is the standard explicit (Euler) discrete super-twisting plus the exact ``T^2/2`` term of
the held input, as :mod:`jaxftc.adaptive_filter` integrates with its coefficients frozen at
``t_k``. It keeps what the sampled sliding mode really does: with the exact ``sgn`` the
output error settles to ``O(T^2)`` and ``nu`` chatters by ``k2 T`` per sample about ``M1 f``, an
``O(T)`` estimate error (Levant 1998, 2003, for the sampled differentiator), larger still with
measurement noise. An implicit discretisation would remove that numerical chattering but is a
different estimator from the one in the literature that this compares.

First sample: ``y_hat = y_0`` (no output error to start), ``nu = 0``. ``f_hat`` divides by the
``M1`` of the last sample read (``M1`` of the decoupled channel is bounded away from 0).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

from .base import Channel, Estimator, Gain, round4

#: Levant's rule: k1 = PROPORTIONAL_RULE sqrt(L), k2 = INTEGRAL_RULE L.
PROPORTIONAL_RULE = 1.5
INTEGRAL_RULE = 1.1


class SuperTwistingParams(NamedTuple):
    """Gains of the super-twisting observer (see :attr:`SuperTwistingObserver.gains`)."""

    derivative_bound: Array  # L > 0, (output unit)/s^2
    smoothing: Array  # eps >= 0, output unit


class SuperTwistingCoefficients(NamedTuple):
    """Per-rollout constants of the observer at sample time ``T``."""

    sample_time: Array  # T, s
    proportional_gain: Array  # k1 = 1.5 sqrt(L), (output unit)^{1/2}/s
    integral_gain: Array  # k2 = 1.1 L, (output unit)/s^2
    smoothing: Array  # eps, output unit


class SuperTwistingState(NamedTuple):
    """Observer state before a sample: output estimate, disturbance estimate, last ``M1``."""

    output_estimate: Array  # y_hat, output unit
    disturbance_estimate: Array  # nu, estimate of M1 f, (output unit)/s
    last_m1: Array  # M1 of the last sample (1 before the first), divides nu into f_hat
    started: Array  # 0 before the first sample (y_hat is set to y_0 there), 1 after


def smooth_sign(error: Array, smoothing: Array) -> Array:
    """``phi2``: ``tanh(e / eps)`` for ``eps > 0``, ``sgn(e)`` for ``eps = 0`` (dimensionless)."""
    positive = smoothing > 0
    safe = jnp.where(positive, smoothing, jnp.ones_like(smoothing))
    return jnp.where(positive, jnp.tanh(error / safe), jnp.sign(error))


def smooth_root_sign(error: Array, smoothing: Array) -> Array:
    """``phi1``: ``e (e^2 + eps^2)^{-1/4}``, ``= |e|^{1/2} sgn(e)`` for ``eps = 0``, in
    (output unit)^{1/2}; slope ``eps^{-1/2}`` at ``e = 0``. At ``e = eps = 0`` (the first
    sample with the exact sign) it is 0 with a finite (not the true, infinite) slope, so
    gradients through it stay finite instead of ``inf * 0``."""
    scale = error * error + smoothing * smoothing
    safe = jnp.where(scale > 0, scale, jnp.ones_like(scale))
    return error * safe**-0.25


@dataclasses.dataclass(frozen=True)
class SuperTwistingObserver(Estimator):
    """Levant's super-twisting observer with Levant's gain rule (module docstring)."""

    divides_by_m1 = True

    name = "super_twisting"
    color = "C6"
    doc = "super-twisting sliding-mode observer (Levant)"
    gains = (
        Gain(
            "derivative_bound",
            None,
            "(output unit)/s^2",
            "L: bound on |d(M1 f)/dt|, the rate of the disturbance entering dy/dt; "
            "k1 = 1.5 sqrt(L), k2 = 1.1 L (Levant's rule)",
        ),
        Gain(
            "smoothing",
            None,
            "(output unit)",
            "eps: boundary layer of the sign, sgn(e) -> tanh(e/eps) (0: exact sign, "
            "no useful gradient in the error; default: the measurement noise's std in y)",
            nonnegative=True,
        ),
    )
    Params = SuperTwistingParams

    def derive(self, gains: dict, channel: Channel) -> dict:
        """``derivative_bound``: ``L = w |M1(x0)| F`` (the channel's fault term may sweep the
        breakaway force in ``1/w`` s); ``smoothing``: ``sqrt(r)``, a boundary layer as wide as
        the noise in ``y``."""
        gains = dict(gains)
        if gains["derivative_bound"] is None:
            gains["derivative_bound"] = round4(channel.bandwidth * channel.m1 * channel.force)
        if gains["smoothing"] is None:
            gains["smoothing"] = round4(math.sqrt(channel.output_noise))
        return gains

    def coefficients(
        self, params: SuperTwistingParams, sample_time: Array
    ) -> SuperTwistingCoefficients:
        """Per-rollout constants at sample time ``T`` (s): Levant's gains from ``L``."""
        dtype = sample_time.dtype
        bound = jnp.asarray(params.derivative_bound, dtype)
        return SuperTwistingCoefficients(
            sample_time=sample_time,
            proportional_gain=PROPORTIONAL_RULE * jnp.sqrt(bound),
            integral_gain=INTEGRAL_RULE * bound,
            smoothing=jnp.asarray(params.smoothing, dtype),
        )

    def init(
        self, params: SuperTwistingParams, coeffs: SuperTwistingCoefficients
    ) -> SuperTwistingState:
        """State before the first sample: ``nu = 0`` (``y_hat`` is set at the first sample)."""
        zero = jnp.zeros_like(coeffs.sample_time)
        return SuperTwistingState(zero, zero, jnp.ones_like(zero), zero)

    def update(
        self,
        state: SuperTwistingState,
        output: Array,
        m1: Array,
        m2: Array,
        coeffs: SuperTwistingCoefficients,
    ) -> SuperTwistingState:
        """Integrate the observer over one sample with ``e_k`` and ``M2_k`` held.

        Args:
            state: state before sample ``k``.
            output: ``y_k``, the decoupled output (paper Eq. 13).
            m1: ``M1_k`` (paper Eq. 14).
            m2: ``M2_k`` (paper Eq. 15, with ``u_k``), held over the sample.
            coeffs: from :meth:`coefficients`.

        Returns:
            The state before sample ``k + 1``.
        """
        c = coeffs
        output_estimate = jnp.where(state.started > 0, state.output_estimate, output)
        error = output - output_estimate
        sign = smooth_sign(error, c.smoothing)
        nu = state.disturbance_estimate
        nu_rate = c.integral_gain * sign
        output_next = (
            output_estimate
            + c.sample_time * (m2 + c.proportional_gain * smooth_root_sign(error, c.smoothing) + nu)
            + 0.5 * c.sample_time * c.sample_time * nu_rate
        )
        return SuperTwistingState(
            output_next,
            nu + c.sample_time * nu_rate,
            jnp.asarray(m1, nu.dtype),
            jnp.ones_like(state.started),
        )

    def friction_estimate(self, state: SuperTwistingState) -> Array:
        """Friction force estimate ``F_hat = -nu / M1`` (N)."""
        return -state.disturbance_estimate / state.last_m1
