"""Kalman filter with a random-walk friction state (docs/model.md, "Rival estimators": ``kalman``).

The fault ``f = -F`` is a random walk beside the decoupled output ``y`` of the channel
``dy/dt = M1 f + M2``; discrete and time-varying, because ``M1_k`` and ``M2_k`` change every
sample::

    [y; f]_{k+1} = [[1, T M1_k], [0, 1]] [y; f]_k + [T M2_k; 0] + w_k,
                                                      w_k ~ N(0, diag(q_y T, q_f T))
    z_k = y_k + v_k,                                  v_k ~ N(0, r)

Euler's rule for ``y`` is exact here, not an approximation: with ``M1``, ``M2`` held over the
sample (zero-order hold, as the input is) and ``f`` constant over it, ``y_{k+1} - y_k =
T (M1_k f + M2_k)``; the white noises stand for what drifts within a sample. In the continuous
limit the model is ``dy/dt = M1 f + M2 + w_y``, ``df/dt = w_f`` with intensities ``q_y``, ``q_f``
and a measurement of intensity ``R_c = r T`` (``r`` is a per-sample variance). For constant
``M1`` and ``q_y = 0`` the steady filter is then ``f_hat/f = w_n^2 / (s^2 + sqrt(2) w_n s +
w_n^2)``, a second-order Butterworth with ``w_n^4 = q_f M1^2 / R_c`` (spectral factorisation of
``1 + (q_f / R_c) |M1 / s^2|^2``); :func:`friction_intensity_for_bandwidth` inverts it.

Timing (as :mod:`jaxftc.estimators.base`): the state before sample ``k`` holds the prediction
``y_hat_{k|k-1}``, ``f_hat_{k|k-1}``, ``P_{k|k-1}``, and the friction estimate used at sample ``k``
is ``-f_hat_{k|k-1}``. :meth:`KalmanFilter.update` corrects with ``z_k = y_k``, then predicts
with ``M1_k``, ``M2_k`` (known once ``u_k`` is chosen) to give the prediction for ``k + 1``.

The 2x2 covariance is carried as its UD factors (Bierman 1977), three scalars ``P = U D U^T``,
``U = [[1, mu], [0, 1]]``, ``D = diag(d_y, d_f)``: ``d_f = P_ff``, ``mu = P_yf / P_ff``,
``d_y = P_yy - P_yf^2 / P_ff`` (the output variance given the fault). Written out for this
model, both the correction and the prediction update each factor by sums, products and
quotients of nonnegative terms only (no difference of variances anywhere), so ``P`` is
symmetric and positive definite by construction, in float32 too, where the textbook
``P - K C P`` rounds to a singular ``P`` once ``r`` is small against ``P``; and scalars fuse
better under ``vmap`` than 2x2 matrix calls.

First sample: the prior on ``y`` is diffuse (``P_yy(0) = inf``), so the first correction sets
``y_hat = y_0`` exactly (gain ``[1, 0]``, posterior ``P = diag(r, P_f(0))``) and ``f_hat`` stays 0.
That is the limit of a large ``P_yy(0)`` without its rounding, and it starts the filter with no
artificial output transient; the ``started`` flag in the state selects it, without Python
branching.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

from .base import Channel, Estimator, Gain, round4


class KalmanParams(NamedTuple):
    """Gains of the Kalman filter (see :attr:`KalmanFilter.gains`)."""

    friction_intensity: Array  # q_f > 0, N^2/s
    output_intensity: Array  # q_y >= 0, (output unit)^2/s
    output_noise: Array  # r > 0, (output unit)^2
    initial_friction_variance: Array  # P_f(0) > 0, N^2


class KalmanCoefficients(NamedTuple):
    """Per-rollout constants of the filter at sample time ``T``."""

    sample_time: Array  # T, s
    friction_increment: Array  # q_f T, N^2
    output_increment: Array  # q_y T, (output unit)^2
    output_noise: Array  # r, (output unit)^2
    initial_friction_variance: Array  # P_f(0), N^2


class KalmanState(NamedTuple):
    """Prediction before a sample: estimates and the UD factors of ``P_{k|k-1}``."""

    output_estimate: Array  # y_hat_{k|k-1}, output unit
    fault_estimate: Array  # f_hat_{k|k-1}, N; the friction estimate is -f_hat
    output_variance_given_fault: Array  # d_y = P_yy - P_yf^2 / P_ff
    friction_variance: Array  # d_f = P_ff, N^2
    output_fault_regression: Array  # mu = P_yf / P_ff, (output unit)/N
    started: Array  # 0 before the first sample (diffuse prior on y), 1 after


def friction_intensity_for_bandwidth(
    bandwidth: Array, m1: Array, output_noise: Array, sample_time: Array
) -> Array:
    """``q_f`` that gives the steady filter a Butterworth ``f_hat/f`` of natural frequency
    ``bandwidth``, for constant ``M1`` and ``q_y = 0``, in the continuous limit.

    With the measurement intensity ``R_c = r T``, ``w_n^4 = q_f M1^2 / R_c``; so
    ``q_f = w_n^4 r T / M1^2``. The discrete filter's poles are ``exp(s T)`` of the continuous
    ones ``w_n exp(+-3j pi/4)`` up to ``O(w_n T)``.

    Args:
        bandwidth: ``w_n``, rad/s.
        m1: ``M1`` of the channel (paper Eq. 14), (output unit)/(N s).
        output_noise: ``r``, variance of one output sample, (output unit)^2.
        sample_time: ``T``, s.

    Returns:
        ``q_f``, N^2/s.
    """
    return bandwidth**4 * output_noise * sample_time / m1**2


@dataclasses.dataclass(frozen=True)
class KalmanFilter(Estimator):
    """Time-varying Kalman filter on ``[y; f]`` with a random-walk fault (module docstring)."""

    name = "kalman"
    color = "C5"
    doc = "Kalman filter with a random-walk friction state"
    gains = (
        Gain(
            "friction_intensity",
            None,
            "N^2/s",
            "q_f: intensity of the random walk of the fault f = -F (how fast friction may "
            "wander); sets the bandwidth, see friction_intensity_for_bandwidth",
        ),
        Gain(
            "output_intensity",
            0.0,
            "(output unit)^2/s",
            "q_y: intensity of the process noise on the output (unmodelled drift of y)",
            nonnegative=True,
            tuned=False,
        ),
        Gain(
            "output_noise",
            None,
            "(output unit)^2",
            "r: variance of one output sample, from the measurement noise "
            "(r = sum_i (d xbar / d x_i)^2 sigma_i^2)",
            tuned=False,  # the steady gain depends on q_f / r alone: q_f is tuned
        ),
        Gain(
            "initial_friction_variance",
            None,
            "N^2",
            "P_f(0): variance of the fault before the first sample (f_hat starts at 0)",
            tuned=False,
        ),
    )
    Params = KalmanParams

    def derive(self, gains: dict, channel: Channel) -> dict:
        """``output_noise``: the measurement noise seen in ``y``; ``friction_intensity``: a
        Butterworth estimate at the comparable bandwidth
        (:func:`friction_intensity_for_bandwidth`); ``initial_friction_variance``: ``F^2``."""
        gains = dict(gains)
        if gains["output_noise"] is None:
            gains["output_noise"] = round4(channel.output_noise)
        if gains["friction_intensity"] is None:
            q = friction_intensity_for_bandwidth(
                channel.bandwidth, channel.m1, gains["output_noise"], channel.sample_time
            )
            gains["friction_intensity"] = round4(float(q))
        if gains["initial_friction_variance"] is None:
            gains["initial_friction_variance"] = round4(channel.force**2)
        return gains

    def coefficients(self, params: KalmanParams, sample_time: Array) -> KalmanCoefficients:
        """Per-rollout constants at sample time ``T`` (s)."""
        dtype = sample_time.dtype
        return KalmanCoefficients(
            sample_time=sample_time,
            friction_increment=jnp.asarray(params.friction_intensity, dtype) * sample_time,
            output_increment=jnp.asarray(params.output_intensity, dtype) * sample_time,
            output_noise=jnp.asarray(params.output_noise, dtype),
            initial_friction_variance=jnp.asarray(params.initial_friction_variance, dtype),
        )

    def init(self, params: KalmanParams, coeffs: KalmanCoefficients) -> KalmanState:
        """Prior before the first sample: ``f_hat = 0``, ``P_ff = P_f(0)``, ``y`` diffuse."""
        p_f = coeffs.initial_friction_variance
        zero = jnp.zeros_like(p_f)
        return KalmanState(zero, zero, zero, p_f, zero, zero)

    def correction_gain(
        self, state: KalmanState, coeffs: KalmanCoefficients
    ) -> tuple[Array, Array]:
        """Kalman gain ``K = P_{k|k-1} C^T / (C P_{k|k-1} C^T + r)`` of the next correction.

        Args:
            state: prediction before sample ``k``.
            coeffs: from :meth:`coefficients`.

        Returns:
            ``(K_y, K_f)``: ``y_hat`` and ``f_hat`` move by these times the innovation
            ``y_k - y_hat_{k|k-1}``; ``(1, 0)`` at the first sample (diffuse prior on ``y``).
        """
        d_y, d_f, mu = (
            state.output_variance_given_fault,
            state.friction_variance,
            state.output_fault_regression,
        )
        p_yy = d_y + mu * mu * d_f
        innovation_variance = p_yy + coeffs.output_noise
        started = state.started > 0
        gain_y = jnp.where(started, p_yy / innovation_variance, jnp.ones_like(p_yy))
        gain_f = jnp.where(started, mu * d_f / innovation_variance, jnp.zeros_like(p_yy))
        return gain_y, gain_f

    def update(
        self,
        state: KalmanState,
        output: Array,
        m1: Array,
        m2: Array,
        coeffs: KalmanCoefficients,
    ) -> KalmanState:
        """Correct with ``z_k = y_k``, then predict sample ``k + 1``.

        Args:
            state: prediction before sample ``k``.
            output: ``y_k``, the decoupled output (paper Eq. 13).
            m1: ``M1_k`` (paper Eq. 14), held over the sample.
            m2: ``M2_k`` (paper Eq. 15, with ``u_k``), held over the sample.
            coeffs: from :meth:`coefficients`.

        Returns:
            The prediction before sample ``k + 1``.
        """
        c = coeffs
        r = c.output_noise
        d_y, d_f, mu = (
            state.output_variance_given_fault,
            state.friction_variance,
            state.output_fault_regression,
        )
        gain_y, gain_f = self.correction_gain(state, c)
        innovation = output - state.output_estimate
        y_post = state.output_estimate + gain_y * innovation
        f_post = state.fault_estimate + gain_f * innovation

        # Measurement update of the UD factors (r / (d_y + r) and (d_y + r) / S lie in (0, 1]).
        started = state.started > 0
        d_y_plus_r = d_y + r
        innovation_variance = d_y_plus_r + mu * mu * d_f
        d_y_post = jnp.where(started, r * d_y / d_y_plus_r, r)
        d_f_post = jnp.where(started, d_f * d_y_plus_r / innovation_variance, d_f)
        mu_post = jnp.where(started, mu * r / d_y_plus_r, jnp.zeros_like(mu))

        # Time update P' = A P A^T + diag(q_y T, q_f T), A = [[1, T M1], [0, 1]].
        h = c.sample_time * m1
        mu_shifted = mu_post + h
        d_f_next = d_f_post + c.friction_increment
        mu_next = d_f_post * mu_shifted / d_f_next
        d_y_next = (
            d_y_post
            + c.output_increment
            + mu_shifted * mu_shifted * d_f_post * c.friction_increment / d_f_next
        )
        y_next = y_post + h * f_post + c.sample_time * m2
        return KalmanState(
            y_next, f_post, d_y_next, d_f_next, mu_next, jnp.ones_like(state.started)
        )

    def friction_estimate(self, state: KalmanState) -> Array:
        """Friction force estimate ``F_hat = -f_hat_{k|k-1}`` (N)."""
        return -state.fault_estimate

    @staticmethod
    def covariance(state: KalmanState) -> tuple[Array, Array, Array]:
        """``(P_yy, P_yf, P_ff)`` of the predicted covariance ``P_{k|k-1}`` from its UD factors
        (``P_yy = inf`` before the first sample: the diffuse prior)."""
        d_y, d_f, mu = (
            state.output_variance_given_fault,
            state.friction_variance,
            state.output_fault_regression,
        )
        p_yy = jnp.where(state.started > 0, d_y + mu * mu * d_f, jnp.inf)
        return p_yy, mu * d_f, d_f
