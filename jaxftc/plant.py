"""Cart-pole plant in input-affine form (paper Eq. 2-3, checked in MODEL.md).

State ``x = [cart_position, cart_velocity, pole_angle, pole_angular_velocity]``
(m, m/s, rad, rad/s), pole angle measured from the upright, positive towards +x.
Input ``u`` is the actuator force on the cart (N), ``fault = -friction`` enters
through the same vector field as ``u``, and ``d`` is a torque at the pole pivot (N m)::

    dx/dt = n(x) + g(x) u + l(x) f + p_d(x) d,      l = g.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array


class CartPoleParams(NamedTuple):
    """Physical parameters of the cart-pole (a pytree: sample, perturb, differentiate)."""

    cart_mass: Array  # M, kg
    pole_mass: Array  # m, kg (point mass at the tip)
    pole_length: Array  # L, m
    gravity: Array  # g, m/s^2


def _mass_matrix_det(x: Array, p: CartPoleParams) -> Array:
    return p.cart_mass + p.pole_mass * jnp.sin(x[2]) ** 2


def drift(x: Array, p: CartPoleParams) -> Array:
    """Drift vector field ``n(x)`` of paper Eq. 3. Shape ``(4,)``."""
    M, m, L, g = p
    s, c = jnp.sin(x[2]), jnp.cos(x[2])
    D = _mass_matrix_det(x, p)
    return jnp.stack(
        [
            x[1],
            (m * L * x[3] ** 2 * s - m * g * s * c) / D,
            x[3],
            ((M + m) * g * s - m * L * x[3] ** 2 * s * c) / (D * L),
        ]
    )


def input_field(x: Array, p: CartPoleParams) -> Array:
    """Input vector field ``g(x)`` (equal to the fault field ``l(x)``). Shape ``(4,)``."""
    D = _mass_matrix_det(x, p)
    zero = jnp.zeros_like(D)
    return jnp.stack([zero, 1.0 / D, zero, -jnp.cos(x[2]) / (D * p.pole_length)])


fault_field = input_field
"""Fault vector field ``l(x)``: friction acts where the actuator does (``l = g``)."""


def disturbance_field(x: Array, p: CartPoleParams) -> Array:
    """Pivot-torque vector field ``p_d(x)`` of paper Eq. 3. Shape ``(4,)``."""
    M, m, L, _ = p
    D = _mass_matrix_det(x, p)
    zero = jnp.zeros_like(D)
    return jnp.stack([zero, -jnp.cos(x[2]) / (D * L), zero, (M + m) / (m * D * L**2)])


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
    return drift(x, p) + input_field(x, p) * (u - friction) + disturbance_field(x, p) * d


def energy(x: Array, p: CartPoleParams) -> Array:
    """Total mechanical energy (J), zero potential at the pivot height.

    ``E = (M+m) v^2/2 + m L v w cos(th) + m L^2 w^2/2 + m g L cos(th)``; conserved by
    :func:`vector_field` when ``u = friction = d = 0``.
    """
    M, m, L, g = p
    v, th, w = x[1], x[2], x[3]
    return (
        0.5 * (M + m) * v**2
        + m * L * v * w * jnp.cos(th)
        + 0.5 * m * L**2 * w**2
        + m * g * L * jnp.cos(th)
    )


def horizontal_momentum_velocity(x: Array, p: CartPoleParams) -> Array:
    """Decoupled output of paper Eq. 13: ``x2 + m L x4 cos(x3) / (M + m)`` (m/s).

    The cart-pole's horizontal momentum divided by ``M + m``; the pivot torque is internal,
    so it cannot change it (``L_{p_d} xbar = 0``).
    """
    M, m, L, _ = p
    return x[1] + m * L * x[3] * jnp.cos(x[2]) / (M + m)
