"""The compensator selector: which estimator's force is added to the LQR action.

``u = u_LQR + F_comp`` once switched on, ``F_comp`` the estimate of the estimator that
``compensator.kind`` names (:mod:`jaxftc.estimators`: the registry). A selector is a one-hot
vector over the registered estimators (:func:`kinds`), a pytree leaf: one compiled rollout
serves every compensator it runs, and ``vmap`` over stacked selectors runs them side by side
(paired comparisons).

:data:`KINDS` are the paper's four (what ``reproduce`` and the Monte Carlo compare by default);
``ALL`` and ``RIVALS`` are read from the registry when asked for (an estimator registered later
is in them).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from . import estimators

KINDS = estimators.PAPER
"""The paper's compensators: none, the NLGA filter, the model-based one, the true friction."""


def kinds() -> tuple[str, ...]:
    """Every compensator kind, in selector order (:func:`jaxftc.estimators.kinds`)."""
    return estimators.kinds()


def __getattr__(name: str):
    if name == "ALL":  # every compensator kind, in selector order
        return estimators.kinds()
    if name == "RIVALS":  # the estimators compiled in only when selected
        return estimators.selected()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def one_hot(kind: str, dtype=jnp.float32) -> Array:
    """Selector of compensator ``kind``: a one-hot ``(len(kinds()),)`` over :func:`kinds`."""
    index(kind)
    return jnp.asarray([k == kind for k in kinds()], dtype)


def index(kind: str) -> int:
    """Position of ``kind`` in :func:`kinds` (and in a selector; the paper's four come first,
    so it is also the position in a batch over :data:`KINDS`)."""
    all_kinds = kinds()
    if kind not in all_kinds:
        raise ValueError(f"compensator {kind!r} is not one of {', '.join(all_kinds)}")
    return all_kinds.index(kind)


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
