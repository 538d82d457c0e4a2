"""References ``r(t)`` of a plant's tracked output, and their velocity ``dr/dt``.

The plant turns ``(r, dr/dt)`` into the reference state
(:meth:`jaxftc.plants.Plant.reference_state`); ``dr/dt`` is used with velocity feedforward
(``reference.feedforward``) and is zero otherwise.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

KINDS = ("sawtooth", "sine", "square", "constant")


class ReferenceParams(NamedTuple):
    amplitude: Array  # sawtooth/square rise from offset to offset + amplitude; sine peak
    period: Array  # s
    offset: Array  # output unit


def position(kind: str, t: Array, p: ReferenceParams) -> Array:
    """Reference of the tracked output at time ``t`` (s). ``kind`` is static."""
    phase = t / p.period - jnp.floor(t / p.period)
    if kind == "sawtooth":
        return p.offset + p.amplitude * phase
    if kind == "sine":
        return p.offset + p.amplitude * jnp.sin(2 * jnp.pi * t / p.period)
    if kind == "square":
        return p.offset + p.amplitude * (phase < 0.5)
    if kind == "constant":
        return p.offset + 0.0 * t
    raise ValueError(f"reference kind {kind!r} is not one of {', '.join(KINDS)}")


def position_and_velocity(kind: str, t: Array, p: ReferenceParams) -> tuple[Array, Array]:
    """``(r(t), dr/dt)``; the derivative by forward-mode autodiff (between the jumps of a
    sawtooth or square wave: ``amplitude/period`` and ``0``)."""
    return jax.jvp(lambda s: position(kind, s, p), (t,), (jnp.ones_like(t),))
