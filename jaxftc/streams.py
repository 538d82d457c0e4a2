"""How a run's PRNG key becomes its measurement noise and disturbance: the noise strategies.

A strategy gives, at sample ``k``, the ``n`` measurement-noise values (one per state, already
scaled by ``noise.state_std``) and the held disturbance ``d_k``, from standard normals drawn
in float32 whatever the dtype (float32 and float64 runs of one key see the same noise):

- ``"per_step"``: sample ``k``'s ``n + 1`` normals are ``jax.random.normal(fold_in(key, k))``
  (:func:`jaxftc.noise.step_normals`), pipelined one sample ahead in the loop's state (sample
  ``k``'s draw is made at step ``k - 1``; values carried by the loop are computed once per
  step, where XLA:CPU would otherwise copy the hashes into every kernel that reads the
  measurement, about 3x slower). No horizon-sized arrays; the noise at sample ``k`` does not
  depend on the horizon.
- ``"counter"``: the same shape from a counter-based hash of ``(key, k, j)``
  (:func:`jaxftc.noise.counter_normals`), pipelined the same way; about 0.8x the step time of
  ``"per_step"`` on CPU at batch 4096. The Monte Carlo's.
- ``"block"``: the whole ``(n_steps, n)`` noise and ``(n_steps,)`` disturbance drawn up front
  and fed to the loop as scan inputs.

All are white Gaussian with the configured std; they are different realisations.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from . import noise

KINDS = ("block", "per_step", "counter")


class Draw(NamedTuple):
    """The carried part of a pipelined stream: sample ``k``'s standard normals (float32) and,
    for ``per_step``, the key of sample ``k + 1``."""

    normals: tuple
    next_key: object


def constants(kind: str, key: Array):
    """What the stream needs of ``key`` at every sample, computed once per run."""
    return noise.counter_key(key) if kind == "counter" else key


def init(kind: str, consts, n: int) -> Draw | tuple:
    """The carried state before sample 0 (``()`` for ``block``)."""
    if kind == "per_step":
        return Draw(
            noise.step_normals(consts, jnp.uint32(0), n + 1),
            noise.sample_key(consts, jnp.uint32(1)),
        )
    if kind == "counter":
        return Draw(noise.counter_normals(consts, jnp.uint32(0), n + 1), ())
    return ()


def block_inputs(kind: str, key: Array, n_steps: int, n: int, noise_std, disturbance_std, dtype):
    """The scan inputs of the ``block`` stream, ``(noise (n_steps, n), disturbance
    (n_steps,))``; ``()`` for the pipelined ones."""
    if kind != "block":
        return ()
    k_noise, k_dist = jax.random.split(key)
    state_noise = jax.random.normal(k_noise, (n_steps, n), jnp.float32).astype(dtype)
    return (
        state_noise * noise_std[None, :],
        jax.random.normal(k_dist, (n_steps,), jnp.float32).astype(dtype) * disturbance_std,
    )


def sample(kind: str, consts, carried, k: Array, inputs: tuple, noise_std, disturbance_std, dtype):
    """Sample ``k``'s noise: ``(noise_k (tuple of n scalars), d_k, carried state for k + 1)``.

    ``inputs`` are sample ``k``'s slice of :func:`block_inputs`."""
    if kind == "block":
        state_noise, d_k = inputs
        n = state_noise.shape[0]
        return tuple(state_noise[j] for j in range(n)), d_k, carried
    n = len(carried.normals) - 1
    draw = [v.astype(dtype) for v in carried.normals]
    if kind == "counter":
        nxt = Draw(noise.counter_normals(consts, k + jnp.uint32(1), n + 1), ())
    else:
        nxt = Draw(
            noise.sample_normals(carried.next_key, n + 1),
            noise.sample_key(consts, k + jnp.uint32(2)),
        )
    noise_k = tuple(draw[j] * noise_std[j] for j in range(n))
    return noise_k, draw[n] * disturbance_std, nxt
