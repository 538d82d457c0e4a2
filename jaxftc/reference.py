"""References ``r(t)`` of a plant's tracked output, and their velocity ``dr/dt``.

The plant turns ``(r, dr/dt)`` into the reference state
(:meth:`jaxftc.plants.Plant.reference_state`); ``dr/dt`` is used with velocity feedforward
(``reference.feedforward``) and is zero otherwise.

``"recorded"`` follows the samples of a record (:mod:`jaxftc.records`, the scenario's
``[record]``): :func:`recorded` interpolates them linearly. At a simulation sampled like the
record (the usual case: the loop is the one that ran) the loop reads exactly the recorded
samples at its sample instants, as the real controller did, and holding or interpolating would
be the same; at another rate the linear interpolant keeps the reference continuous (no
artificial steps for the feedback to react to) and its slope is the samples' finite-difference
velocity, the feedforward a sampled controller could compute. Past the last sample it holds the
last value.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

KINDS = ("sawtooth", "sine", "square", "constant", "recorded")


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
    if kind == "recorded":
        raise ValueError("reference kind 'recorded' follows samples: use recorded()")
    raise ValueError(f"reference kind {kind!r} is not one of {', '.join(KINDS)}")


def position_and_velocity(kind: str, t: Array, p: ReferenceParams) -> tuple[Array, Array]:
    """``(r(t), dr/dt)``; the derivative by forward-mode autodiff (between the jumps of a
    sawtooth or square wave: ``amplitude/period`` and ``0``)."""
    return jax.jvp(lambda s: position(kind, s, p), (t,), (jnp.ones_like(t),))


class RecordedSignals(NamedTuple):
    """Recorded samples the loop follows (:class:`jaxftc.rollout.LoopParams` ``recorded``)."""

    reference: Array | None  # (N,) the recorded reference, or None
    input: Array | None  # (N,) the recorded input (open-loop records), or None
    steps: Array  # record samples per loop sample (loop sample time / record sample time)


def recorded(samples: Array, position: Array) -> tuple[Array, Array]:
    """``(value, slope)`` of ``samples`` at the fractional sample ``position`` (sample ``k`` of
    the loop is at ``k * RecordedSignals.steps``): the value linearly interpolated, the slope
    the central differences ``(s[i+1] - s[i-1]) / 2`` linearly interpolated (one-sided at the
    ends), per record sample: divide by the record's sample time for a rate. Central, because
    the slope of the segment ahead would lead the velocity by half a sample. Held at the first
    and last samples outside them."""
    n = samples.shape[0]
    last = jnp.asarray(n - 1, position.dtype)
    inside = position < last
    position = jnp.clip(position, 0.0, last)
    i0 = jnp.clip(jnp.floor(position), 0, max(n - 2, 0)).astype(jnp.int32)
    frac = position - i0.astype(position.dtype)

    def at(i):
        return jax.lax.dynamic_index_in_dim(samples, jnp.clip(i, 0, n - 1), keepdims=False)

    def central(i):  # (s[i+1] - s[i-1]) / 2, one-sided at the ends
        hi, lo = jnp.minimum(i + 1, n - 1), jnp.maximum(i - 1, 0)
        return (at(hi) - at(lo)) / (hi - lo).astype(samples.dtype)

    a, b = at(i0), at(i0 + 1)
    slope = central(i0) + frac * (central(i0 + 1) - central(i0))
    return a + frac * (b - a), jnp.where(inside, slope, jnp.zeros_like(slope))
