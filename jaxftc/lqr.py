"""LQR state feedback on the upright linearisation (paper Sec. 4).

``A, B`` come from ``jax.jacfwd`` of the frictionless plant at ``x0 = [x1d, 0, 0, 0]``; the gain
from ``control.lqr``. The control law is ``u = -K (x_meas - x_ref)``.
"""

from __future__ import annotations

import control
import jax
import jax.numpy as jnp
import numpy as np

from . import plant


def linearize(params: plant.CartPoleParams, cart_position: float = 0.0):
    """Jacobians of the frictionless, undisturbed plant at the upright equilibrium.

    Returns:
        ``(A, B)`` as float64 NumPy arrays, shapes ``(4, 4)`` and ``(4, 1)``.
    """
    params = plant.CartPoleParams(*(np.float64(v) for v in params))
    x0 = np.array([cart_position, 0.0, 0.0, 0.0])

    def f(x, u):
        return plant.vector_field(x, u, 0.0 * u, 0.0 * u, params)

    with jax.default_device(jax.local_devices(backend="cpu")[0]):
        a = jax.jacfwd(f, argnums=0)(jnp.asarray(x0), jnp.asarray(0.0))
        b = jax.jacfwd(f, argnums=1)(jnp.asarray(x0), jnp.asarray(0.0))
    return np.asarray(a, np.float64), np.asarray(b, np.float64).reshape(4, 1)


def gain(params: plant.CartPoleParams, state_weight, input_weight):
    """LQR gain for the nominal cart-pole.

    Args:
        params: the controller's (nominal) model.
        state_weight: ``Q``: a ``(4,)`` diagonal or a ``(4, 4)`` matrix.
        input_weight: ``R`` (scalar).

    Returns:
        ``(K, closed_loop_poles)``: ``K`` shape ``(4,)``, poles shape ``(4,)`` complex.
    """
    a, b = linearize(params)
    q = np.asarray(state_weight, np.float64)
    q = np.diag(q) if q.ndim == 1 else q
    k, _, poles = control.lqr(a, b, q, np.atleast_2d(np.asarray(input_weight, np.float64)))
    return np.asarray(k, np.float64).reshape(4), np.asarray(poles)
