"""The model-based compensator of paper Eq. 17 as an estimator (``compensator.kind = "model"``).

``F_hat = Fc sign(v_f) + Fv v_f`` (plus a constant offset force) on the measured sliding
velocity low-pass filtered by ``lam/(s + lam)`` (paper Sec. 4). Its gains are the scenario's
``[compensator] model_*`` keys; unset, each follows the plant's (``friction.coulomb``,
``friction.viscous``, ``friction.offset``) or the filter's bandwidth, so a stale model is an
explicit choice. It runs in every loop (the metrics report its estimate).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

from ..friction import smooth_sign
from .base import Estimator, Gain, Sample


class ModelCompensatorParams(NamedTuple):
    coulomb: Array  # Fc of the model, N
    viscous: Array  # Fv of the model, N s/m
    bandwidth: Array  # velocity low-pass bandwidth, rad/s
    smoothing: Array  # eps of sign(v) -> tanh(v/eps); 0 = exact
    offset: Array  # constant offset force, N


def model_velocity_decay(p: ModelCompensatorParams, sample_time: Array) -> Array:
    """Per-sample decay ``exp(-lam T)`` of the velocity low-pass (compute once per rollout)."""
    return jnp.exp(-p.bandwidth * sample_time)


def model_velocity_update(
    filtered: Array,
    measured: Array,
    p: ModelCompensatorParams,
    sample_time: Array,
    decay: Array | None = None,
) -> Array:
    """One sample of the unity-gain low-pass ``lam/(s+lam)`` (exact for a held input).

    ``decay`` is :func:`model_velocity_decay`, when the caller has it already.
    """
    if decay is None:
        decay = model_velocity_decay(p, sample_time)
    return decay * filtered + (1.0 - decay) * measured


def model_friction(
    filtered_velocity: Array, p: ModelCompensatorParams, smooth: bool | None = None
) -> Array:
    """Model-based friction estimate of paper Eq. 17 on the filtered velocity, N (without the
    constant ``p.offset``, which the loop adds where the scenario has one). ``smooth``:
    :func:`jaxftc.friction.smooth_sign`'s static choice (``None``: by ``p.smoothing > 0``)."""
    sign = smooth_sign(filtered_velocity, p.smoothing, smooth)
    return p.coulomb * sign + p.viscous * filtered_velocity


@dataclasses.dataclass(frozen=True)
class ModelCompensator(Estimator):
    """Coulomb + viscous friction model on the low-passed measured velocity (paper Eq. 17).

    The fields are static options taken from the loop (:meth:`specialise`).
    """

    velocity_index: int = 1  # the plant's sliding-velocity state
    smooth: bool | None = False  # LoopConfig.smooth_friction
    offset: bool = False  # LoopConfig.friction_offset: add the constant offset force

    name = "model"
    doc = "model-based Coulomb + viscous compensator on the filtered velocity (paper Eq. 17)"
    section = "compensator"
    key_prefix = "model_"
    params_field = "model_compensator"
    runs = "always"
    color = "C3"
    gains = (
        Gain(
            "coulomb",
            None,
            "N",
            "Fc of the model-based compensator",
            nonnegative=True,
            follows="friction.coulomb",
        ),
        Gain(
            "viscous",
            None,
            "N s/m",
            "Fv of the model-based compensator",
            nonnegative=True,
            follows="friction.viscous",
        ),
        Gain(
            "bandwidth",
            None,
            "rad/s",
            "velocity low-pass bandwidth of the model-based compensator",
            follows="filter.bandwidth",
        ),
        Gain(
            "smoothing",
            None,
            "m/s",
            "eps of sign(v) -> tanh(v/eps)",
            nonnegative=True,
            follows="friction.smoothing",
            scenario=False,
        ),
        Gain(
            "offset",
            None,
            "N",
            "offset force of the model-based compensator",
            real=True,
            follows="friction.offset",
        ),
    )
    Params = ModelCompensatorParams

    def specialise(self, config) -> ModelCompensator:
        return dataclasses.replace(
            self,
            velocity_index=config.plant.velocity_index,
            smooth=config.smooth_friction,
            offset=config.friction_offset,
        )

    def coefficients(self, params: ModelCompensatorParams, sample_time: Array):
        return (params, sample_time, model_velocity_decay(params, sample_time))

    def init_state(self, params, coeffs, dtype) -> Array:
        return jnp.zeros((), dtype)  # the filtered velocity

    def estimate(self, state: Array, sample: Sample, coeffs) -> tuple[Array, Array]:
        params, sample_time, decay = coeffs
        measured = sample.measured_state[self.velocity_index]
        velocity = model_velocity_update(state, measured, params, sample_time, decay=decay)
        force = model_friction(velocity, params, self.smooth)
        if self.offset:
            force = force + params.offset
        return force, velocity
