"""Cart position references ``r(t)``; the full reference state is ``[r, 0, 0, 0]``."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

KINDS = ("sawtooth", "sine", "square", "constant")


class ReferenceParams(NamedTuple):
    amplitude: Array  # m: sawtooth/square rise from offset to offset + amplitude; sine peak
    period: Array  # s
    offset: Array  # m


def position(kind: str, t: Array, p: ReferenceParams) -> Array:
    """Reference cart position at time ``t`` (s), m. ``kind`` is static."""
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
