"""LQR state feedback on a plant's linearisation (paper Sec. 4).

``A, B`` come from ``jax.jacfwd`` of the plant's frictionless, undisturbed vector field at its
equilibrium (:meth:`jaxftc.plants.Plant.equilibrium`). Two ways to the gain:

- :func:`gain`: the continuous-time LQR in float64 on NumPy arrays, what :func:`jaxftc.build`
  uses (a constant of the built loop): SciPy's Riccati solver, the same calls as
  ``control.lqr`` makes without slycot (equal to it in the tests), without importing
  python-control, which loads matplotlib and ``scipy.signal`` (1.7 s of every command's start);
- :func:`design`: the same gain inside JAX (:mod:`jaxftc.care`), a differentiable function of
  the nominal parameters, ``Q`` and ``R`` (``jit``/``vmap``/``grad``), what
  :meth:`jaxftc.ClosedLoop.redesign` uses to co-design the controller with the filter.

The control law is ``u = -K (x_meas - x_ref)``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import care
from .plants import Plant


def linearize(plant: Plant, params):
    """Jacobians of the frictionless, undisturbed plant at its equilibrium.

    Args:
        plant: the plant.
        params: its parameters (:attr:`Plant.Params`, or anything ``plant.params`` reads).

    Returns:
        ``(A, B)`` as float64 NumPy arrays, shapes ``(n, n)`` and ``(n, 1)``.
    """
    return _linearize(plant, tuple(float(v) for v in params))


@functools.lru_cache(maxsize=64)
def _linearize(plant: Plant, params: tuple[float, ...]):
    # In float64 where JAX has x64 enabled (else float32, as every other computation).
    # Memoised: build checks the problem and designs the gain on the same linearisation.
    p = plant.Params(*(np.float64(v) for v in params))
    x0, u0 = plant.equilibrium(p)
    with jax.default_device(jax.local_devices(backend="cpu")[0]):
        x0 = jnp.asarray(np.asarray(x0, np.float64))
        u0 = jnp.asarray(np.float64(u0))
        a, b = _jacobians_at(plant, p, x0, u0)
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64).reshape(plant.n_states, 1)
    a.flags.writeable = b.flags.writeable = False  # shared by every caller of the cache
    return a, b


@functools.partial(jax.jit, static_argnums=0)
def _jacobians_at(plant: Plant, p, x0, u0):
    # One compiled program: eager jacfwd compiles every primitive on its own (seconds).
    n = plant.n_states

    def f(x, u):
        return jnp.stack(plant.vector_field(tuple(x[j] for j in range(n)), u, 0.0 * u, 0.0 * u, p))

    return jax.jacfwd(f, argnums=0)(x0, u0), jax.jacfwd(f, argnums=1)(x0, u0)


def _weights(state_weight, input_weight) -> tuple[np.ndarray, np.ndarray]:
    """``(Q, R)`` as float64 matrices: ``Q`` from an ``(n,)`` diagonal or an ``(n, n)``
    matrix, ``R`` ``(1, 1)``."""
    q = np.asarray(state_weight, np.float64)
    return np.diag(q) if q.ndim == 1 else q, np.atleast_2d(np.asarray(input_weight, np.float64))


def gain(plant: Plant, params, state_weight, input_weight):
    """LQR gain on the linearisation of ``plant`` with ``params`` (the controller's model).

    Args:
        plant: the plant.
        params: the nominal parameters.
        state_weight: ``Q``: an ``(n,)`` diagonal or an ``(n, n)`` matrix.
        input_weight: ``R`` (scalar).

    Returns:
        ``(K, closed_loop_poles)``: ``K`` shape ``(n,)``, poles shape ``(n,)`` complex.
    """
    import scipy.linalg

    a, b = linearize(plant, params)
    q, r = _weights(state_weight, input_weight)
    # What control.lqr(a, b, q, r) computes by its SciPy method (tests/test_lqr.py checks the
    # two agree): the stabilising Riccati solution X, K = R^-1 B' X, poles eig(A - B K).
    x = scipy.linalg.solve_continuous_are(a, b, q, r)
    k = np.linalg.solve(r, b.T @ x)
    poles = np.linalg.eigvals(a - b @ k)
    return np.asarray(k, np.float64).reshape(plant.n_states), np.asarray(poles)


def jacobians(plant: Plant, params):
    """``(A, B)`` of :func:`linearize` as JAX arrays, traceable in ``params`` (a
    :attr:`Plant.Params` of arrays, possibly traced), shapes ``(n, n)`` and ``(n, 1)``."""
    n = plant.n_states
    dtype = jnp.result_type(*params)
    x0, u0 = plant.equilibrium(params)
    x0 = jnp.asarray(x0, dtype)
    u0 = jnp.asarray(u0, dtype)

    def f(x, u):
        return jnp.stack(
            plant.vector_field(tuple(x[j] for j in range(n)), u, 0.0 * u, 0.0 * u, params)
        )

    a = jax.jacfwd(f, argnums=0)(x0, u0)
    b = jax.jacfwd(f, argnums=1)(x0, u0)
    return a, b.reshape(n, 1)


def design(plant: Plant, params, state_weight, input_weight):
    """The LQR gain as a differentiable JAX function of the nominal model and the weights.

    Args:
        plant: the plant.
        params: nominal :attr:`Plant.Params` (arrays; may be traced).
        state_weight: ``Q``, an ``(n,)`` diagonal or an ``(n, n)`` matrix.
        input_weight: ``R`` (scalar).

    Returns:
        ``K``, shape ``(n,)``: equal to :func:`gain`'s to about 1e-13 relative in float64;
        derivatives by implicit differentiation of the Riccati equation (:mod:`jaxftc.care`).
    """
    a, b = jacobians(plant, params)
    q = jnp.asarray(state_weight, a.dtype)
    q = jnp.diag(q) if q.ndim == 1 else q
    r = jnp.reshape(jnp.asarray(input_weight, a.dtype), (1, 1))
    return care.lqr_gain(a, b, q, r)[0]


def check(plant: Plant, params, state_weight, input_weight) -> None:
    """Refuse weights or a model without a stabilising LQR solution, before any compile.

    Raises:
        ValueError: one line naming ``controller.state_weight`` / ``controller.input_weight``
            or the nominal plant (see :func:`jaxftc.care.check_problem`).
    """
    a, b = linearize(plant, params)
    q, r = _weights(state_weight, input_weight)
    names = {
        "Q": "controller.state_weight",
        "R": "controller.input_weight",
        "A": f"the nominal {plant.name}'s A",
        "B": "B",
    }
    care.check_problem(a, b, q, r, names)
