"""Friction compensators added to the LQR action: ``u = u_LQR + F_comp`` once switched on.

- ``none``: no compensation.
- ``nlga``: the adaptive filter's estimate ``F_hat = -fhat`` (paper Sec. 3).
- ``model``: paper Eq. 17, ``Fc sign(v_f) + Fv v_f`` (plus a constant offset force), on the
  measured sliding velocity low-pass filtered by ``lam/(s + lam)`` (paper Sec. 4); ``Fc, Fv``
  may differ from the plant's (a stale model).
- ``oracle``: the true friction force at the sample, an upper bound for comparisons.
- the rival estimators of :mod:`jaxftc.estimators` (``eso``, ``dob``, ``kalman``,
  ``super_twisting``): their estimate on the NLGA decoupled channel.

:data:`KINDS` are the paper's four (what ``reproduce`` and the Monte Carlo compare by default);
:data:`ALL` adds the rivals. A selector is one-hot over :data:`ALL`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

from . import estimators
from .friction import smooth_sign

KINDS = ("none", "nlga", "model", "oracle")
"""The paper's compensators: none, the NLGA filter, the model-based one, the true friction."""
RIVALS = estimators.names()
"""The rival channel estimators (:mod:`jaxftc.estimators`)."""
ALL = KINDS + RIVALS
"""Every compensator kind, in selector order."""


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
    constant ``p.offset``, which the rollout adds where the scenario has one). ``smooth``:
    :func:`jaxftc.friction.smooth_sign`'s static choice (``None``: by ``p.smoothing > 0``)."""
    sign = smooth_sign(filtered_velocity, p.smoothing, smooth)
    return p.coulomb * sign + p.viscous * filtered_velocity


def one_hot(kind: str, dtype=jnp.float32) -> Array:
    """Selector of compensator ``kind``: a one-hot ``(len(ALL),)`` over :data:`ALL`.

    The selector is a pytree leaf, not static: one compiled rollout serves every compensator,
    and ``vmap`` over stacked selectors runs them side by side (paired comparisons).
    """
    index(kind)
    return jnp.asarray([k == kind for k in ALL], dtype)


def index(kind: str) -> int:
    """Position of ``kind`` in :data:`ALL` (and in a selector; the paper's four come first, so
    it is also the position in a batch over :data:`KINDS`)."""
    if kind not in ALL:
        raise ValueError(f"compensator {kind!r} is not one of {', '.join(ALL)}")
    return ALL.index(kind)


def selectors(kinds=KINDS, dtype=jnp.float32) -> Array:
    """Stacked :func:`one_hot` selectors of ``kinds``, shape ``(len(kinds), len(ALL))``."""
    return jnp.stack([one_hot(k, dtype) for k in kinds])


def select(selector: Array, estimates: dict[str, Array]) -> Array:
    """The compensating force picked by ``selector`` (from :func:`one_hot`) among
    ``estimates`` (kind -> force; a kind left out compensates nothing)."""
    terms = [selector[index(k)] * f for k, f in estimates.items()]
    total = terms[0]
    for term in terms[1:]:
        total = total + term
    return total
