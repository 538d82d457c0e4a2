"""Friction models on the cart (paper Eq. 16-17, LuGre of Olsson et al. 1998).

One interface for every model: a model is named by a static string and evaluated as::

    force = friction_force(model, velocity, z, params)
    dz/dt = friction_state_rate(model, velocity, z, params)

``z`` is the internal (bristle) state; static models ignore it and have ``dz/dt = 0``.
``params.smoothing`` (m/s) replaces ``sign(v)`` with ``tanh(v / smoothing)`` when positive,
which makes the models differentiable for gradient work; ``0`` gives the exact models.

Every function takes an optional static ``smooth``: ``None`` (default) decides by the value of
``params.smoothing`` (traced: both ``tanh`` and ``sign`` are computed and one selected);
``True``/``False`` fixes the choice at trace time, so that a loop that never smooths does not
compute a ``tanh`` per evaluation (:class:`jaxftc.rollout.LoopConfig` ``smooth_friction``).
``smooth=True`` needs ``params.smoothing > 0``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

MODELS = ("stribeck", "coulomb_viscous", "lugre", "none")


class FrictionParams(NamedTuple):
    """Friction coefficients (a pytree)."""

    coulomb: Array  # Fc, N
    static: Array  # Fs, N (breakaway force)
    viscous: Array  # Fv, N s/m
    stribeck_velocity: Array  # vs, m/s
    smoothing: Array  # eps, m/s; 0 = exact sign(v)
    lugre_stiffness: Array  # sigma0, N/m (LuGre bristle stiffness)
    lugre_damping: Array  # sigma1, N s/m (LuGre bristle damping)


def smooth_sign(v: Array, smoothing: Array, smooth: bool | None = None) -> Array:
    """``sign(v)`` when ``smoothing == 0``, else ``tanh(v / smoothing)`` (``smooth``: the same
    choice made statically, module docstring)."""
    if smooth is not None:
        return jnp.tanh(v / smoothing) if smooth else jnp.sign(v)
    safe = jnp.where(smoothing > 0, smoothing, 1.0)
    return jnp.where(smoothing > 0, jnp.tanh(v / safe), jnp.sign(v))


def stribeck_curve(v: Array, p: FrictionParams) -> Array:
    """Sliding friction magnitude without the viscous part, ``Fc + (Fs-Fc) exp(-(v/vs)^2)``."""
    return p.coulomb + (p.static - p.coulomb) * jnp.exp(-((v / p.stribeck_velocity) ** 2))


def stribeck(v: Array, p: FrictionParams, smooth: bool | None = None) -> Array:
    """Paper Eq. 16: ``[Fc + (Fs - Fc) exp(-(v/vs)^2)] sign(v) + Fv v`` (N)."""
    return stribeck_curve(v, p) * smooth_sign(v, p.smoothing, smooth) + p.viscous * v


def coulomb_viscous(v: Array, p: FrictionParams, smooth: bool | None = None) -> Array:
    """Paper Eq. 17: ``Fc sign(v) + Fv v`` (N)."""
    return p.coulomb * smooth_sign(v, p.smoothing, smooth) + p.viscous * v


def _lugre_rate(v: Array, z: Array, p: FrictionParams, smooth: bool | None) -> Array:
    # dz/dt = v - sigma0 |v| z / g(v), with |v| = v sign(v) so smoothing carries over.
    abs_v = v * smooth_sign(v, p.smoothing, smooth)
    return v - p.lugre_stiffness * abs_v * z / stribeck_curve(v, p)


def friction_state_rate(
    model: str, v: Array, z: Array, p: FrictionParams, smooth: bool | None = None
) -> Array:
    """Rate of the internal friction state ``dz/dt`` (m/s); zero for static models."""
    if model == "lugre":
        return _lugre_rate(v, z, p, smooth)
    _check(model)
    return jnp.zeros_like(z)


def friction_force(
    model: str, v: Array, z: Array, p: FrictionParams, smooth: bool | None = None
) -> Array:
    """Friction force on the cart (N), opposing the motion.

    Args:
        model: one of :data:`MODELS` (static: selects the code path at trace time).
        v: cart velocity, m/s.
        z: internal state (LuGre bristle deflection, m); ignored by static models.
        p: coefficients.
        smooth: static choice of ``tanh`` over ``sign`` (module docstring); ``None``: by
            ``p.smoothing > 0``.
    """
    if model == "stribeck":
        return stribeck(v, p, smooth)
    if model == "coulomb_viscous":
        return coulomb_viscous(v, p, smooth)
    if model == "lugre":
        rate = _lugre_rate(v, z, p, smooth)
        return p.lugre_stiffness * z + p.lugre_damping * rate + p.viscous * v
    _check(model)
    return jnp.zeros_like(v)


def _check(model: str) -> None:
    if model not in MODELS:
        raise ValueError(f"friction model {model!r} is not one of {', '.join(MODELS)}")
