"""A prismatic drive: the EMPS linear axis (Electro-Mechanical Positioning System).

The published identified model of the nonlinear system identification benchmark (A. Janot,
M. Gautier, M. Brunot, "Data set and reference models of EMPS", Workshop on Nonlinear System
Identification Benchmarks, Eindhoven, 2019): a reflected mass with Coulomb + viscous friction
and a constant offset force, driven through a saturated amplifier (35.15 N/V, +-10 V, so
``|u| <= 351.5 N``) and controlled by a P-PI cascade at 1 kHz::

    M d^2q/dt^2 = u - F(dq/dt) - F_off          (no disturbance channel: p_d = 0)

State ``x = [position, velocity]`` (m, m/s), input ``u`` the motor force (N). The velocity is the
decoupled output (``M1 = 1/M``, ``M2 = u/M``). The cascade ``v = Kv (Kp (r - q) - dq/dt)`` is the
state feedback ``u = -K (x - x_ref)`` with ``K = 35.15 Kv [Kp, 1]``, the scenario's
``controller.gain``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import jax.numpy as jnp
from jax import Array

from .base import Parameter, Plant, State, uniform

DRIVE_GAIN = 35.15  # N/V
VOLTAGE_LIMIT = 10.0  # V
POSITION_GAIN = 160.18  # Kp, 1/s
VELOCITY_GAIN = 243.45  # Kv, V/(m/s)
CASCADE_GAIN = (DRIVE_GAIN * VELOCITY_GAIN * POSITION_GAIN, DRIVE_GAIN * VELOCITY_GAIN)
"""The published P-PI cascade as a state-feedback gain, ``[N/m, N s/m]``."""


class LinearAxisParams(NamedTuple):
    """Physical parameters of the axis."""

    mass: Array  # M, kg (reflected)


@dataclass(frozen=True)
class LinearAxis(Plant):
    """The EMPS axis; tracked output the position; the published cascade as explicit gain."""

    name: ClassVar[str] = "linear_axis"
    title: ClassVar[str] = "linear axis (EMPS benchmark)"
    states: ClassVar[tuple[State, ...]] = (State("position", "m"), State("velocity", "m/s"))
    parameters: ClassVar[tuple[Parameter, ...]] = (
        Parameter("mass", 95.1089, "kg", "M (reflected mass, EMPS)", plant_default=104.61979),
    )
    Params: ClassVar[type] = LinearAxisParams
    velocity_index: ClassVar[int] = 1
    input_unit: ClassVar[str] = "N"
    output_name: ClassVar[str] = "position"
    output_unit: ClassVar[str] = "m"
    excursion_name: ClassVar[str] = "velocity"
    excursion_unit: ClassVar[str] = "m/s"
    divergence_limits: ClassVar[tuple[float, ...]] = (1.0, math.inf)

    def drift(self, x, p):
        return (x[1], jnp.zeros_like(x[1]))

    def input_field(self, x, p):
        zero = jnp.zeros_like(p.mass)
        return (zero, 1.0 / p.mass)

    def disturbance_field(self, x, p):
        zero = jnp.zeros_like(p.mass)
        return (zero, zero)

    def vector_field(self, x, u, friction, d, p):
        return (x[1], (u - friction) / p.mass)

    def decoupled_output(self, x, p):
        return x[1]

    def state_scale(self):
        return (0.2, 0.3)

    def tracked_output(self, x):
        return x[0]

    def reference_state(self, r, r_dot):
        return (r, r_dot)

    def excursion(self, x):
        return x[1]

    def scenario_defaults(self):
        return {
            "friction": {
                "model": "coulomb_viscous",
                "coulomb": 20.3935,
                "static": 20.3935,
                "viscous": 203.5034,
                "offset": -3.1648,
            },
            "reference": {"kind": "sine", "amplitude": 0.1, "period": 5.0, "feedforward": True},
            "controller": {
                "gain": list(CASCADE_GAIN),
                "max_input": DRIVE_GAIN * VOLTAGE_LIMIT,
                "state_weight": [1.0e10, 1.0e3],
                "input_weight": 1.0e-2,
            },
            "noise": {"state_std": [1e-6, 1e-3]},
            "disturbance": {"std": 0.0},
            # On the reference at t = 0 (the sine's speed 2 pi A / T), so that runs measured
            # from t = 0 (the Monte Carlo's) see the friction, not a saturated start-up.
            "initial": {"state": [0.0, 2 * math.pi * 0.1 / 5.0]},
        }

    def default_distribution(self):
        u = uniform
        return {
            "plant.mass": u(0.9, 1.1),
            "friction.coulomb": u(0.7, 2.0),
            "friction.viscous": u(0.7, 2.0),
            "friction.offset": u(0.5, 1.5),
            "noise_std": u(0.5, 2.0),
        }
