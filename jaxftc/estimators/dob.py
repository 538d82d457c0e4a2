"""Disturbance observer on the decoupled channel (docs/model.md, "Rival estimators").

Ohnishi's disturbance observer: the channel's nominal inverse model, ``f = (s y - M2) / M1``,
made proper by a low-pass Q-filter::

    fhat = Q(s) [(s y - M2) / M1],      Q(s) = w_q / (s + w_q),      fhat(0) = 0

realised for constant ``M1`` without differentiating ``y``::

    d/dt w = w_q (y - w),   d/dt v = w_q (M2 - v),   fhat = (w_q (y - w) - v) / M1

so that ``fhat/f = w_q / (s + w_q)``: the same first-order transfer as the NLGA filter's
(``fhat/f`` about ``beta/(s + beta)``). Sources: K. Ohnishi, "A new servo method in
mechatronics", Trans. Japanese Society of Electrical Engineers 107-D, 1987; K. Ohnishi,
M. Shibata, T. Murakami, "Motion control for advanced mechatronics", IEEE/ASME Trans.
Mechatronics 1(1), 1996.

Discretisation at the sample time ``T``. At sample ``k`` the Q-filter is brought from ``t_{k-1}``
to ``t_k`` exactly, with ``M1`` and ``M2`` held at ``M1_{k-1}``, ``M2_{k-1}`` (zero-order hold, as
the input ``u`` is) and ``y`` linear between ``y_{k-1}`` and ``y_k`` (first-order hold: ``y`` is a
state, it does not jump), as :mod:`jaxftc.adaptive_filter` brings its filters. Then ``s y`` is
the constant secant over the sample and the Q-filter's input ``(s y - M2) / M1`` is the constant

    f_m,k = ((y_k - y_{k-1}) / T - M2_{k-1}) / M1_{k-1},

exactly the fault's mean over the sample (the channel gives ``y_k - y_{k-1} =
T (M1_{k-1} mean(f) + M2_{k-1})``). The exact response of ``Q`` to it is::

    fhat_k = exp(-x) fhat_{k-1} + (1 - exp(-x)) f_m,k
           = fhat_{k-1} + ((1 - exp(-x)) / T) r_k / M1_{k-1},        x = w_q T,

with the residual ``r_k = y_k - y_{k-1} - T (M2_{k-1} + M1_{k-1} fhat_{k-1})``, the increment of
``y`` that the current estimate does not explain (the second line works with it, small once the
estimate is right, rather than with the secant).
For constant ``M1`` this is the exact discretisation of the two low-passes above (``w`` driven by
the ramp of ``y``, as ``adaptive_filter``'s ``ramp_gain``; ``v`` by the held ``M2``), to rounding;
the tests check it. For ``M1`` changing between samples it keeps ``fhat = Q[(s y - M2) / M1]``
exactly, while dividing the filtered ``w_q (y - w) - v`` by the current ``M1`` would not: that
realisation is exact only for constant ``M1``. So ``fhat`` is the exact first-order low-pass of
the fault's per-sample means whatever ``M1`` and ``M2`` do, unconditionally stable in ``w_q T``;
for smoothly varying ``M1``, ``M2`` the holds make the error ``O(T)``. The secant is no
discretisation artefact: ``Q`` has relative degree one, so ``fhat / y`` has the high-frequency gain
``w_q / M1`` in continuous time too, and the weight ``1 - exp(-x)``, about ``w_q T``, on ``f_m``
gives the same. ``M1`` must not vanish (the NLGA design checks ``M1 != 0``).

Start: ``w(t_0) = y_0`` and ``v(t_0) = 0``, both filters at rest with their signals starting at
``t_0`` (``Q`` applied from ``t_0`` with zero state): then ``fhat(t_0) = 0`` and, for a constant
fault, ``fhat(t_k) = f (1 - exp(-w_q t_k))`` whatever ``M1`` and ``M2`` do. (``v(t_0) = M2_0``,
``v`` already settled, would start ``fhat`` at ``-M2_0 / M1_0``; ``w(t_0) = 0`` would feed the
filter a step of ``y_0``.) In the form above: ``fhat_0 = 0``, nothing filtered at the first sample.

Timing (:mod:`jaxftc.estimators.base`): the update at sample ``k`` uses ``y_k`` with the previous
sample's held ``M1``, ``M2`` and stores ``M1_k``, ``M2_k``; the estimate it leaves is
``fhat(t_k)``, which a controller uses at sample ``k + 1`` and holds over the sample.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

from .base import Estimator, Gain


class DOBParams(NamedTuple):
    """Gain of the disturbance observer."""

    q_bandwidth: Array  # w_q > 0, rad/s: Q(s) = w_q/(s + w_q)


class DOBState(NamedTuple):
    """Observer after a sample: its fault estimate at that sample, and the sample's output and
    inputs (``M1``, ``M2`` held over the next sample)."""

    fault_estimate: Array  # fhat at the last sample; the friction estimate is -fhat
    last_output: Array
    last_m1: Array  # 1 before the first sample (a placeholder that is never used)
    last_m2: Array
    started: Array  # 0 before the first sample, 1 after


class DOBCoefficients(NamedTuple):
    """Per-sample constants of the discretised observer (computed once per rollout)."""

    rate: Array  # (1 - exp(-w_q T)) / T, 1/s: the weight of r_k / M1 in fhat_k
    sample_time: Array  # T, s


@dataclasses.dataclass(frozen=True)
class DisturbanceObserver(Estimator):
    """Ohnishi disturbance observer with a first-order Q-filter, exact over a sample (module
    docstring)."""

    divides_by_m1 = True

    name = "dob"
    color = "C4"
    doc = "disturbance observer, nominal inverse + first-order Q filter"
    gains = (
        Gain(
            "q_bandwidth",
            12.0,
            "rad/s",
            "Q-filter bandwidth w_q: Q(s) = w_q/(s + w_q), fhat/f = Q (Ohnishi). The default "
            "12 rad/s gives the transfer of the NLGA filter at its default beta = 12 "
            "(fhat/f about beta/(s + beta))",
        ),
    )
    Params = DOBParams

    def coefficients(self, params: DOBParams, sample_time: Array) -> DOBCoefficients:
        """Constants of the exact-over-a-sample discretisation at sample time ``T`` (s)."""
        rate = -jnp.expm1(-params.q_bandwidth * sample_time) / sample_time
        return DOBCoefficients(rate=rate, sample_time=jnp.asarray(sample_time, rate.dtype))

    def init(self, params: DOBParams, coeffs: DOBCoefficients) -> DOBState:
        """State before the first sample: ``fhat = 0``."""
        zero = jnp.zeros_like(coeffs.rate)
        return DOBState(zero, zero, jnp.ones_like(zero), zero, zero)

    def update(
        self, state: DOBState, output: Array, m1: Array, m2: Array, coeffs: DOBCoefficients
    ) -> DOBState:
        """Bring the Q-filter from the last sample to this one.

        Args:
            state: state after the last sample.
            output: measured decoupled output ``y_k`` (paper Eq. 13), m/s.
            m1: ``M1_k`` (paper Eq. 14), 1/kg; held over the next sample.
            m2: ``M2_k`` (paper Eq. 15) with the input applied over the next sample, m/s^2.
            coeffs: from :meth:`coefficients`.

        Returns:
            The state at this sample (``fhat(t_k)``, used at the next sample).
        """
        fhat = state.fault_estimate
        residual = (
            output - state.last_output - coeffs.sample_time * (state.last_m2 + state.last_m1 * fhat)
        )
        # started = 0 at the first sample: nothing filtered yet, fhat stays 0.
        fhat_next = fhat + state.started * coeffs.rate * residual / state.last_m1
        return DOBState(fhat_next, output, m1, m2, jnp.ones_like(state.started))

    def friction_estimate(self, state: DOBState) -> Array:
        """Friction force estimate ``F_hat = -fhat`` (N), held over the next sample."""
        return -state.fault_estimate
