"""Friction estimators on the NLGA decoupled channel, beside the paper's adaptive filter.

Each reads the channel ``dy/dt = M1 f + M2`` of the plant's NLGA design (so it works on every
plant) and is selected by ``compensator.kind``; its gains are the scenario section named after it
(``[eso] observer_bandwidth = ...``). See :mod:`jaxftc.estimators.base` for the interface and
docs/model.md ("Rival estimators") for the equations and the default gains.

- ``eso``: linear extended state observer (Han; Gao 2003), :mod:`.eso`.
- ``dob``: disturbance observer, nominal inverse + first-order Q filter (Ohnishi), :mod:`.dob`.
- ``kalman``: Kalman filter with a random-walk friction state, :mod:`.kalman`.
- ``super_twisting``: Levant's super-twisting sliding-mode observer, :mod:`.super_twisting`.
"""

from __future__ import annotations

import functools

from .base import Estimator as Estimator
from .base import Gain as Gain
from .dob import DisturbanceObserver as DisturbanceObserver
from .eso import ExtendedStateObserver as ExtendedStateObserver
from .kalman import KalmanFilter as KalmanFilter
from .super_twisting import SuperTwistingObserver as SuperTwistingObserver

COMPARABLE_BANDWIDTH = 12.0
"""rad/s: the bandwidth at which the default gains are set, the NLGA filter's at the paper's
gains (once converged its estimate follows ``f_hat' = beta (f - f_hat)``, beta = 12 1/s)."""

_REGISTRY: dict[str, Estimator] = {
    e.name: e
    for e in (
        ExtendedStateObserver(),
        DisturbanceObserver(),
        KalmanFilter(),
        SuperTwistingObserver(),
    )
}


def names() -> tuple[str, ...]:
    """Names of the shipped rival estimators (the ``compensator.kind`` values)."""
    return tuple(_REGISTRY)


def check_channel(name: str, plant, nominal) -> None:
    """Refuse estimator ``name`` on ``plant`` when the channel does not meet its needs.

    An estimator that divides by ``M1`` (:attr:`Estimator.divides_by_m1`: ``eso``, ``dob``,
    ``super_twisting``) needs ``M1`` of one sign over the plant's design-check states
    (:meth:`~jaxftc.plants.Plant.sample_states`; the NLGA design already needs ``M1 != 0`` at
    each): where ``M1`` changes sign the estimate passes through a division by zero.

    Raises:
        DesignError: naming the estimator, the plant and two states of opposite ``M1``.
    """
    import jax.numpy as jnp
    import numpy as np

    from ..nlga import DesignError

    estimator = get(name)
    if not estimator.divides_by_m1:
        return
    states = np.asarray(plant.sample_states(), np.float64)
    dtype = jnp.asarray(nominal[0]).dtype
    m1 = np.asarray(_m1_at_states(plant)(jnp.asarray(states, dtype), nominal))
    if np.all(m1 > 0) or np.all(m1 < 0):
        return

    def where(i):
        pairs = zip(plant.state_names, states[i].tolist(), strict=True)
        return ", ".join(f"{n} = {v:.3g}" for n, v in pairs)

    i, j = int(np.argmax(m1)), int(np.argmin(m1))
    raise DesignError(
        f"compensator.kind = {name!r} divides by M1, which changes sign on plant "
        f"{plant.name!r}: M1 = {m1[i]:.3g} at {where(i)} and {m1[j]:.3g} at {where(j)} "
        "(use nlga or kalman, which do not divide by M1)"
    )


@functools.cache
def _m1_at_states(plant):
    """``M1`` of ``plant``'s decoupled output at a batch of states, ``(states, nominal)``, as
    one compiled program kept per plant (as :func:`jaxftc.nlga.plant_design` keeps its
    checks): the closed form where the plant has one (checked by the design, which runs
    first). Eagerly, every primitive of the autodiff ``M1`` compiles on its own (4.3 s of a
    build against 0.6 s, on a loaded core); a fresh program per call recompiled at every
    build of a loop that divides by ``M1``."""
    import jax

    from ..nlga import plant_output

    out = plant_output(plant)

    def m1(x, nominal):
        return out.m1(tuple(x[j] for j in range(plant.n_states)), nominal)

    return jax.jit(jax.vmap(m1, (0, None)))


def get(name: str) -> Estimator:
    """The estimator called ``name``.

    Raises:
        KeyError: for an unknown name, listing the known ones.
    """
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown estimator {name!r} (known: {', '.join(_REGISTRY)})") from None
