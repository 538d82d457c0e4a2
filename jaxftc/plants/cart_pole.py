"""The paper's cart-pole in input-affine form (paper Eq. 2-3; ``docs/model.md``).

State ``x = [cart_position, cart_velocity, pole_angle, pole_angular_velocity]``
(m, m/s, rad, rad/s), pole angle measured from the upright, positive towards +x.
Input ``u`` is the actuator force on the cart (N), ``fault = -friction`` enters
through the same vector field as ``u``, and ``d`` is a torque at the pole pivot (N m)::

    dx/dt = n(x) + g(x) u + l(x) f + p_d(x) d,      l = g.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .base import Parameter, Plant, State, stack, uniform


class CartPoleParams(NamedTuple):
    """Physical parameters of the cart-pole (a pytree: sample, perturb, differentiate)."""

    cart_mass: Array  # M, kg
    pole_mass: Array  # m, kg (point mass at the tip)
    pole_length: Array  # L, m
    gravity: Array  # g, m/s^2


# sin on [-pi/4, pi/4]: r + r^3 P(r^2); cos: 1 - r^2/2 + r^4 Q(r^2) (fdlibm/Cephes minimax).
_SIN64 = (
    -1.66666666666666324348e-01,
    8.33333333332248946124e-03,
    -1.98412698298579493134e-04,
    2.75573137070700676789e-06,
    -2.50507602534068634195e-08,
    1.58969099521155010221e-10,
)
_COS64 = (
    4.16666666666666019037e-02,
    -1.38888888888741095749e-03,
    2.48015872894767294178e-05,
    -2.75573143513906633035e-07,
    2.08757232129817482790e-09,
    -1.13596475577881948265e-11,
)
_SIN32 = (-1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4)
_COS32 = (4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5)
# pi/2 in three parts (Cody-Waite), each with few enough bits that k * part is exact.
_PIO2_64 = (1.57079632673412561417e00, 6.07710050650619224932e-11, 2.02226624879595063154e-21)
_PIO2_32 = (1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8)


def _horner(z: Array, coeffs) -> Array:
    acc = jnp.asarray(coeffs[-1], z.dtype)
    for c in coeffs[-2::-1]:
        acc = acc * z + c
    return acc


@jax.custom_jvp
def sin_cos(x: Array) -> tuple[Array, Array]:
    """``(sin x, cos x)`` from one range reduction, by polynomials only.

    Why: XLA's CPU ``sin``/``cos`` cost several times a multiply-add polynomial and are
    evaluated separately; the plant needs both at every RK4 stage. Absolute error below
    ``1 eps`` for ``|x| < 1e4`` in float32 and below ``6 eps`` for ``|x| < 1e6`` in float64
    (Cody-Waite reduction; it grows like ``|x| eps`` beyond). Derivatives are the exact
    ``(cos, -sin)`` of the returned values.
    """
    x = jnp.asarray(x)
    double = x.dtype == jnp.float64
    p1, p2, p3 = _PIO2_64 if double else _PIO2_32
    k = jnp.round(x * (2.0 / np.pi))
    r = ((x - k * p1) - k * p2) - k * p3
    z = r * r
    s = r + r * z * _horner(z, _SIN64 if double else _SIN32)
    c = 1.0 - 0.5 * z + z * z * _horner(z, _COS64 if double else _COS32)
    # Quadrant q = k mod 4: odd q swaps sin and cos; the signs are bits of q and q + 1.
    q = k.astype(jnp.int32)
    swap = (q & 1) == 1
    sin_sign = (1 - (q & 2)).astype(x.dtype)
    cos_sign = (1 - ((q + 1) & 2)).astype(x.dtype)
    return sin_sign * jnp.where(swap, c, s), cos_sign * jnp.where(swap, s, c)


@sin_cos.defjvp
def _sin_cos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = sin_cos(x)
    return (s, c), (c * dx, -s * dx)


def _fields(x, p: CartPoleParams):
    M, m, L, g = p
    s, c = sin_cos(x[2])
    D = M + m * s * s
    zero = jnp.zeros_like(D)
    drift = (
        x[1],
        (m * L * x[3] ** 2 * s - m * g * s * c) / D,
        x[3],
        ((M + m) * g * s - m * L * x[3] ** 2 * s * c) / (D * L),
    )
    inp = (zero, 1.0 / D, zero, -c / (D * L))
    dist = (zero, -c / (D * L), zero, (M + m) / (m * D * L**2))
    return drift, inp, dist


def drift(x: Array, p: CartPoleParams) -> Array:
    """Drift vector field ``n(x)`` of paper Eq. 3. Shape ``(4,)``."""
    return stack(_fields(x, p)[0])


def input_field(x: Array, p: CartPoleParams) -> Array:
    """Input vector field ``g(x)`` (equal to the fault field ``l(x)``). Shape ``(4,)``."""
    return stack(_fields(x, p)[1])


fault_field = input_field
"""Fault vector field ``l(x)``: friction acts where the actuator does (``l = g``)."""


def disturbance_field(x: Array, p: CartPoleParams) -> Array:
    """Pivot-torque vector field ``p_d(x)`` of paper Eq. 3. Shape ``(4,)``."""
    return stack(_fields(x, p)[2])


def vector_field(x: Array, u: Array, friction: Array, d: Array, p: CartPoleParams) -> Array:
    """Right-hand side of paper Eq. 2.

    Args:
        x: state, shape ``(4,)``.
        u: actuator force on the cart, N.
        friction: friction force on the cart, N, opposing motion (the fault is ``-friction``).
        d: pivot torque, N m.
        p: physical parameters.

    Returns:
        ``dx/dt``, shape ``(4,)``.
    """
    return jnp.stack(vector_field_components(x, u, friction, d, p))


def vector_field_components(
    x, u: Array, friction: Array, d: Array, p: CartPoleParams
) -> tuple[Array, Array, Array, Array]:
    """:func:`vector_field` as four scalars, from a state given as any 4-sequence of scalars.

    Equal to ``n + g (u - friction) + p_d d`` (paper Eq. 3) with one ``sin``/``cos`` shared by the
    four fields (the hot path of the rollout).
    """
    M, m, L, g = p
    x2, x3, x4 = x[1], x[2], x[3]
    s, c = sin_cos(x3)
    D = M + m * s * s
    net = u - friction
    mlw2s = m * L * x4 * x4 * s
    # Divisions, not products with 1/D: XLA then keeps each field's fusion small instead of
    # duplicating the shared subexpressions into every consumer (1.6x faster on CPU).
    cart = (mlw2s - m * g * s * c + net - c * d / L) / D
    pole = ((M + m) * g * s - mlw2s * c - c * net + (M + m) * d / (m * L)) / (D * L)
    return x2, cart, x4, pole


def energy(x: Array, p: CartPoleParams) -> Array:
    """Total mechanical energy (J), zero potential at the pivot height.

    ``E = (M+m) v^2/2 + m L v w cos(th) + m L^2 w^2/2 + m g L cos(th)``; conserved by
    :func:`vector_field` when ``u = friction = d = 0``.
    """
    M, m, L, g = p
    v, th, w = x[1], x[2], x[3]
    c = sin_cos(th)[1]
    return 0.5 * (M + m) * v**2 + m * L * v * w * c + 0.5 * m * L**2 * w**2 + m * g * L * c


def horizontal_momentum_velocity(x: Array, p: CartPoleParams) -> Array:
    """Decoupled output of paper Eq. 13: ``x2 + m L x4 cos(x3) / (M + m)`` (m/s).

    The cart-pole's horizontal momentum divided by ``M + m``; the pivot torque is internal,
    so it cannot change it (``L_{p_d} xbar = 0``).
    """
    M, m, L, _ = p
    return x[1] + m * L * x[3] * sin_cos(x[2])[1] / (M + m)


@dataclass(frozen=True)
class CartPole(Plant):
    """The paper's cart-pole: friction on the cart, a torque disturbance at the pivot.

    State ``[cart_position, cart_velocity, pole_angle, pole_angular_velocity]``; tracked output
    the cart position; decoupled output the horizontal momentum over ``M + m`` (Eq. 13); LQR on
    the upright linearisation at the origin (docs/model.md's ``A, B``)."""

    name: ClassVar[str] = "cart_pole"
    title: ClassVar[str] = "cart-pole (the paper's)"
    states: ClassVar[tuple[State, ...]] = (
        State("cart_position", "m"),
        State("cart_velocity", "m/s"),
        State("pole_angle", "rad", "from the upright, positive tilts the tip towards +x"),
        State("pole_angular_velocity", "rad/s"),
    )
    parameters: ClassVar[tuple[Parameter, ...]] = (
        Parameter("cart_mass", 1.0, "kg", "M", plant_default=1.1),
        Parameter("pole_mass", 0.1, "kg", "m (point mass at the pole tip)", plant_default=0.11),
        Parameter("pole_length", 0.3, "m", "L"),
        Parameter("gravity", 9.81, "m/s^2", "g"),
    )
    Params: ClassVar[type] = CartPoleParams
    velocity_index: ClassVar[int] = 1
    input_unit: ClassVar[str] = "N"
    output_name: ClassVar[str] = "cart position"
    output_unit: ClassVar[str] = "m"
    excursion_name: ClassVar[str] = "theta"
    excursion_unit: ClassVar[str] = "rad"
    divergence_limits: ClassVar[tuple[float, ...]] = (5.0, math.inf, 1.0, math.inf)
    excursion_bound: ClassVar[float] = 0.2  # the paper's Fig. 5-6 runs stay within 0.2 rad

    def drift(self, x, p):
        return _fields(x, p)[0]

    def input_field(self, x, p):
        return _fields(x, p)[1]

    def disturbance_field(self, x, p):
        return _fields(x, p)[2]

    def vector_field(self, x, u, friction, d, p):
        return vector_field_components(x, u, friction, d, p)

    def decoupled_output(self, x, p):
        return horizontal_momentum_velocity(x, p)

    def state_scale(self):
        return (1.0, 2.0, 1.4, 5.0)

    def output_rates(self, x, u, p):
        """``M1 = 1/(M+m)``, ``M2 = u/(M+m)`` (docs/model.md): the gravity and centripetal
        terms of ``L_n xbar`` cancel, and ``L_g xbar = (M + m s^2) / ((M+m) D) = 1/(M+m)``.
        The autodiff derivation evaluates ``sin``/``cos``, ``D`` and the fields at the measured
        state every sample to get these: about a tenth of a rollout step."""
        inv = 1.0 / (p.cart_mass + p.pole_mass)
        return jnp.full_like(u, inv), u * inv

    def tracked_output(self, x):
        return x[0]

    def reference_state(self, r, r_dot):
        zero = jnp.zeros_like(r)
        return (r, r_dot, zero, zero)

    def excursion(self, x):
        return x[2]

    def default_distribution(self):
        u = uniform
        return {
            "plant.cart_mass": u(0.9, 1.1),
            "plant.pole_mass": u(0.9, 1.1),
            "plant.pole_length": u(0.95, 1.05),
            "friction_scale": {"family": "fixed", "value": 1.0},
            "friction.coulomb": u(0.7, 2.0),
            "friction.static": u(0.7, 2.0),
            "friction.viscous": u(0.7, 2.0),
            "friction.stribeck_velocity": {"family": "scenario"},
            "noise_std": u(0.5, 2.0),
            "disturbance_std": u(0.5, 2.0),
            "initial.pole_angle": u(-0.05, 0.05),
        }
