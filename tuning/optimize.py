"""Projected first-order optimisation in log space with optax.

The update is ``z <- Pi(z + s * optax_update(g))`` where ``z = log theta``, ``g`` is the
gradient of the *relative* objective ``J(z) / J(z0)`` (so the clipping threshold and the
tolerance do not depend on the units of ``J``), ``Pi`` is the projection onto the box
``[log low, log high]`` (componentwise clipping) and ``s`` a step scale that
halves each time a step lands on a non-finite objective (that step is undone).

The optax chain is ``clip_by_global_norm(clip_norm)`` then Adam (or SGD with momentum 0.9) on
a ``constant`` or ``cosine`` (to a tenth) learning-rate schedule.

Stopping: after ``steps`` steps; or when the best objective improved by less than
``tolerance`` (relative) over the last ``patience`` steps; or when the projected gradient of
``J / J(z0)`` is below ``gradient_tolerance`` (a stationary point, or a box corner); or after
8 rejected steps in a row.
The result is the best iterate seen (the objective is deterministic under common random
numbers, so "best" is well defined).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .config import TuningConfig


class Step(NamedTuple):
    """One evaluated iterate."""

    step: int  # 0 = the starting point
    loss: float  # J at the iterate
    log_values: np.ndarray  # (n,) z
    grad_norm: float  # |dJ/dz| / J(z0), before clipping
    projected_grad_norm: float  # the same, with components pushing out of the box removed
    accepted: bool  # False: non-finite J, the step was undone


class Result(NamedTuple):
    """Outcome of :func:`minimize`."""

    log_values: np.ndarray  # best iterate, (n,)
    loss: float  # J there
    initial_loss: float  # J(z0)
    history: list[Step]
    converged: bool
    reason: str  # why it stopped


def make_optimizer(config: TuningConfig) -> optax.GradientTransformation:
    """The optax chain of the module docstring."""
    if config.schedule == "cosine":
        lr = optax.cosine_decay_schedule(config.learning_rate, config.steps, alpha=0.1)
    else:
        lr = optax.constant_schedule(config.learning_rate)
    if config.optimizer == "adam":
        core = optax.adam(lr)
    else:
        core = optax.sgd(lr, momentum=0.9)
    parts = [core]
    if np.isfinite(config.clip_norm):
        parts.insert(0, optax.clip_by_global_norm(config.clip_norm))
    return optax.chain(*parts)


def projected_gradient(z: np.ndarray, g: np.ndarray, lower, upper) -> np.ndarray:
    """Gradient with the components that push out of the box at an active bound removed."""
    at_low = (z <= lower) & (g > 0)
    at_high = (z >= upper) & (g < 0)
    return np.where(at_low | at_high, 0.0, g)


def minimize(
    value_and_grad: Callable[[np.ndarray], tuple[float, np.ndarray]],
    z0: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    config: TuningConfig,
    callback: Callable[[Step], None] | None = None,
) -> Result:
    """Minimise ``J(z)`` over the box ``lower <= z <= upper``.

    Args:
        value_and_grad: ``z -> (J, dJ/dz)`` (NumPy or JAX arrays).
        z0: start, ``(n,)``; projected into the box.
        lower, upper: box, ``(n,)``.
        config: ``steps``, ``learning_rate``, ``schedule``, ``optimizer``, ``clip_norm``,
            ``tolerance``, ``patience``, ``gradient_tolerance``.
        callback: called with every :class:`Step` (progress lines).

    Returns:
        :class:`Result`.
    """
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    opt = make_optimizer(config)
    z = np.clip(np.asarray(z0, float), lower, upper)

    def evaluate(z):
        j, g = value_and_grad(jnp.asarray(z))
        return float(j), np.asarray(g, float)

    j0, g = evaluate(z)
    if not np.isfinite(j0) or not np.all(np.isfinite(g)) or j0 <= 0:
        raise FloatingPointError(
            f"the objective at the starting point is {j0!r} (gradient {g}): a run failed or "
            "the objective is identically zero; nothing to tune"
        )
    rel = 1.0 / j0
    state = opt.init(jnp.asarray(z))
    update = jax.jit(opt.update)

    def record(k, j, z, g, accepted):
        pg = projected_gradient(z, g, lower, upper)
        s = Step(
            k,
            j,
            z.copy(),
            float(np.linalg.norm(g) * rel),
            float(np.linalg.norm(pg) * rel),
            accepted,
        )
        history.append(s)
        if callback is not None:
            callback(s)
        return s

    history: list[Step] = []
    first = record(0, j0, z, g, True)
    best = first
    bests = [j0]  # best loss after each accepted step
    scale, rejected = 1.0, 0
    converged, reason = False, f"reached steps = {config.steps}"
    gtol = max(config.gradient_tolerance, 1e-12)
    stationary = f"projected gradient below gradient_tolerance = {config.gradient_tolerance:g}"
    if first.projected_grad_norm <= gtol:
        return Result(z, j0, j0, history, True, stationary + " at the start")
    for k in range(1, config.steps + 1):
        updates, new_state = update(jnp.asarray(g * rel), state, jnp.asarray(z))
        z_new = np.clip(z + scale * np.asarray(updates, float), lower, upper)
        j_new, g_new = evaluate(z_new)
        if not (np.isfinite(j_new) and np.all(np.isfinite(g_new))):
            record(k, j_new, z_new, np.zeros_like(g), False)
            scale *= 0.5
            rejected += 1
            if rejected >= 8:
                reason = "8 rejected steps in a row (non-finite objective)"
                break
            continue
        rejected = 0
        z, g, state = z_new, g_new, new_state
        s = record(k, j_new, z, g, True)
        if s.loss < best.loss:
            best = s
        bests.append(best.loss)
        if s.projected_grad_norm <= gtol:
            converged, reason = True, stationary
            break
        if len(bests) > config.patience:
            old = bests[-1 - config.patience]
            if (old - best.loss) / best.loss < config.tolerance:
                converged = True
                reason = (
                    f"best objective improved by < {config.tolerance:g} (relative) "
                    f"over the last {config.patience} steps"
                )
                break
    return Result(best.log_values, best.loss, j0, history, converged, reason)
