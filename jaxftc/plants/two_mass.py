"""A servo drive with an elastic shaft (two-inertia system): motor, compliant coupling, load.

State ``x = [motor_angle, motor_speed, load_angle, load_speed]`` (rad, rad/s); input ``u`` the
motor torque (N m); friction ``F(motor_speed)`` on the motor side; disturbance ``d`` a load
torque on the load side. With ``twist = theta_m - theta_l`` and ``twist_rate = w_m - w_l``::

    J_m dw_m/dt = u - F - k twist - c twist_rate
    J_l dw_l/dt = k twist + c twist_rate + d

The motor speed is decoupled from the load torque (``p_d`` acts on ``w_l`` only) and sees the
friction through ``M1 = 1/J_m``; ``M2 = (u - k twist - c twist_rate)/J_m``. The filter needs both
encoders, as real two-mass drives have. Default values: a small laboratory rig (chosen, not
from a publication; ``docs/model.md``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import jax.numpy as jnp
from jax import Array

from .base import Parameter, Plant, State, uniform


class TwoMassParams(NamedTuple):
    """Physical parameters of the two-mass drive."""

    motor_inertia: Array  # J_m, kg m^2
    load_inertia: Array  # J_l, kg m^2
    shaft_stiffness: Array  # k, N m/rad
    shaft_damping: Array  # c, N m s/rad


@dataclass(frozen=True)
class TwoMass(Plant):
    """Motor + elastic shaft + load; tracked output the load angle; LQR at the origin."""

    name: ClassVar[str] = "two_mass"
    title: ClassVar[str] = "two-mass servo drive (elastic shaft)"
    states: ClassVar[tuple[State, ...]] = (
        State("motor_angle", "rad"),
        State("motor_speed", "rad/s"),
        State("load_angle", "rad"),
        State("load_speed", "rad/s"),
    )
    parameters: ClassVar[tuple[Parameter, ...]] = (
        Parameter("motor_inertia", 2.0e-3, "kg m^2", "J_m", plant_default=2.2e-3),
        Parameter("load_inertia", 6.0e-3, "kg m^2", "J_l", plant_default=6.6e-3),
        Parameter("shaft_stiffness", 20.0, "N m/rad", "k"),
        Parameter("shaft_damping", 2.0e-3, "N m s/rad", "c", nonnegative=True),
    )
    Params: ClassVar[type] = TwoMassParams
    velocity_index: ClassVar[int] = 1
    input_unit: ClassVar[str] = "N m"
    output_name: ClassVar[str] = "load angle"
    output_unit: ClassVar[str] = "rad"
    excursion_name: ClassVar[str] = "shaft twist"
    excursion_unit: ClassVar[str] = "rad"
    divergence_limits: ClassVar[tuple[float, ...]] = (20.0, math.inf, 20.0, math.inf)

    def _coupling(self, x, p):
        return p.shaft_stiffness * (x[0] - x[2]) + p.shaft_damping * (x[1] - x[3])

    def drift(self, x, p):
        torque = self._coupling(x, p)
        return (x[1], -torque / p.motor_inertia, x[3], torque / p.load_inertia)

    def input_field(self, x, p):
        zero = jnp.zeros_like(p.motor_inertia)
        return (zero, 1.0 / p.motor_inertia, zero, zero)

    def disturbance_field(self, x, p):
        zero = jnp.zeros_like(p.load_inertia)
        return (zero, zero, zero, 1.0 / p.load_inertia)

    def vector_field(self, x, u, friction, d, p):
        torque = self._coupling(x, p)
        return (
            x[1],
            (u - friction - torque) / p.motor_inertia,
            x[3],
            (torque + d) / p.load_inertia,
        )

    def decoupled_output(self, x, p):
        return x[1]

    def state_scale(self):
        return (3.0, 5.0, 3.0, 5.0)

    def tracked_output(self, x):
        return x[2]

    def reference_state(self, r, r_dot):
        return (r, r_dot, r, r_dot)

    def excursion(self, x):
        return x[0] - x[2]

    def scenario_defaults(self):
        return {
            "friction": {
                "model": "stribeck",
                "coulomb": 0.02,
                "static": 0.03,
                "viscous": 1.0e-3,
                "stribeck_velocity": 0.05,
            },
            "reference": {"kind": "sine", "amplitude": 1.0, "period": 10.0, "feedforward": True},
            "controller": {"state_weight": [10.0, 0.1, 10.0, 0.1], "input_weight": 10.0},
            "noise": {"state_std": [1e-4, 1e-2, 1e-4, 1e-2]},
            "disturbance": {"std": 5e-3},
            # On the reference at t = 0 (the sine's speed 2 pi A / T, shaft untwisted).
            "initial": {"state": [0.0, 2 * math.pi / 10.0, 0.0, 2 * math.pi / 10.0]},
        }

    def default_distribution(self):
        u = uniform
        return {
            "plant.motor_inertia": u(0.9, 1.1),
            "plant.load_inertia": u(0.8, 1.2),
            "plant.shaft_stiffness": u(0.9, 1.1),
            "friction.coulomb": u(0.7, 2.0),
            "friction.static": u(0.7, 2.0),
            "friction.viscous": u(0.7, 2.0),
            "noise_std": u(0.5, 2.0),
            "disturbance_std": u(0.5, 2.0),
            "initial.load_angle": u(-0.05, 0.05),
        }
