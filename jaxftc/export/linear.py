"""Linear estimators and the linearised loop as python-control systems.

A linear estimator's ``update`` is a linear map of its state and the channel's ``y``, ``M2`` once
``M1`` is held constant and the leaves that do not depend on the signals (the ``started`` flag,
the held ``M1``, the Kalman filter's covariance) sit at their steady values. Its matrices are
``jax.jacfwd`` of that map, exact for a linear map; :func:`statespace` checks the map is linear
(the Jacobians are the same at random points, and no offset) and refuses otherwise.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..nlga import plant_output
from .c import EstimatorModel, _float64, _leaf_names

LINEAR = ("eso", "dob", "kalman")
"""The shipped estimators whose update is linear in ``y`` and ``M2`` for a constant ``M1``
(``kalman``: at its steady-state covariance)."""


class NonlinearEstimator(ValueError):
    """The estimator's update is not a linear map of its state and ``(y, M2)``."""


def channel_m1(loop) -> float:
    """``M1`` of ``loop``'s nominal model at its equilibrium (signed), the constant ``M1`` of
    :func:`statespace`."""
    plant = loop.config.plant
    nominal = _float64(loop.params.nominal)
    x0, _ = plant.equilibrium(nominal)
    x0 = tuple(jnp.asarray(np.float64(v)) for v in np.asarray(x0, np.float64))
    return float(plant_output(plant).m1(x0, nominal))


def _flat_update(model: EstimatorModel, m1: float):
    e, c = model.estimator, model.coefficients
    leaves, tree = jax.tree_util.tree_flatten(model.state0)

    def f(v, u):
        s = jax.tree_util.tree_unflatten(tree, [v[i] for i in range(len(leaves))])
        s = e.update(s, u[0], jnp.asarray(m1, jnp.float64), u[1], c)
        return jnp.stack([jnp.asarray(x, jnp.float64) for x in jax.tree_util.tree_leaves(s)])

    def h(v):
        s = jax.tree_util.tree_unflatten(tree, [v[i] for i in range(len(leaves))])
        return jnp.asarray(e.friction_estimate(s), jnp.float64)

    return f, h, tree


def steady_state(loop, kind: str, m1: float | None = None, max_samples: int = 1_000_000):
    """The estimator's state after it ran on ``y = M2 = 0`` with constant ``M1`` until no leaf
    changes (the Kalman filter's steady-state covariance; estimates 0).

    Args:
        loop: a float64 loop.
        kind: the estimator.
        m1: the constant ``M1`` (default :func:`channel_m1`).
        max_samples: give up after this many samples.

    Returns:
        The state (the estimator's own pytree, float64).

    Raises:
        NonlinearEstimator: no fixed point within ``max_samples``.
    """
    model = EstimatorModel.from_loop(loop, kind)
    m1 = channel_m1(loop) if m1 is None else m1
    f, _, tree = _flat_update(model, m1)
    v0 = jnp.stack([jnp.asarray(x, jnp.float64) for x in jax.tree_util.tree_leaves(model.state0)])
    u0 = jnp.zeros(2, jnp.float64)

    def cond(carry):
        k, v, previous = carry
        # Converged: no leaf moves by more than a few ulp (the last digit may cycle).
        moving = jnp.abs(v - previous) > 4 * jnp.finfo(v.dtype).eps * jnp.abs(v)
        return (k < max_samples) & ((k < 2) | jnp.any(moving))

    def body(carry):
        k, v, _ = carry
        return k + 1, f(v, u0), v

    k, v, _ = jax.jit(lambda v: jax.lax.while_loop(cond, body, (0, f(v, u0), v)))(v0)
    if int(k) >= max_samples:
        raise NonlinearEstimator(
            f"estimator {kind!r}: its state has no fixed point within {max_samples} samples"
        )
    return jax.tree_util.tree_unflatten(tree, list(np.asarray(v)))


def statespace(loop, kind: str, m1: float | None = None, rtol: float = 1e-9):
    """A linear estimator as a discrete python-control system.

    ``x_{k+1} = A x_k + B [y_k, M2_k]``, ``F_hat_k = C x_k`` (``D = 0``: the estimate used at
    sample ``k`` is read before ``k``'s update), ``dt = T``; the state is the estimator's own
    leaves except those held at their steady values (:func:`steady_state`). From the first
    sample on (``started = 1``) with ``M1 = m1`` this is the estimator exactly; a Kalman
    filter also needs its covariance converged.

    Args:
        loop: a float64 loop (x64 enabled).
        kind: ``eso``, ``dob``, ``kalman`` or a user's linear estimator.
        m1: the constant ``M1`` (default :func:`channel_m1`, the nominal model's at its
            equilibrium).
        rtol: linearity tolerance, relative to the largest entry.

    Returns:
        :class:`control.StateSpace` with inputs ``y``, ``M2``, output ``F_hat``, named states.

    Raises:
        NonlinearEstimator: a shipped estimator other than :data:`LINEAR`, or an update that
            is not linear in its state and ``(y, M2)`` (checked at random points). The NLGA
            filter is refused although at a converged covariance and constant ``M1`` its
            update is linear too: its covariance, unlike the Kalman filter's, is meant to
            follow the excitation.
    """
    from .. import estimators

    if kind in estimators.SHIPPED and kind not in LINEAR:
        raise NonlinearEstimator(
            f"estimator {kind!r}: not linear in (y, M2); the linear ones are {', '.join(LINEAR)}"
        )
    return _statespace(loop, kind, m1, rtol)


def _statespace(loop, kind: str, m1: float | None, rtol: float = 1e-9):
    """:func:`statespace` by the numerical check alone (any estimator)."""
    import control

    model = EstimatorModel.from_loop(loop, kind)
    m1 = channel_m1(loop) if m1 is None else m1
    f, h, tree = _flat_update(model, m1)
    steady = steady_state(loop, kind, m1)
    v_star = jnp.stack([jnp.asarray(x, jnp.float64) for x in jax.tree_util.tree_leaves(steady)])
    u0 = jnp.zeros(2, jnp.float64)
    jac = jax.jit(lambda v, u: (jax.jacfwd(f, 0)(v, u), jax.jacfwd(f, 1)(v, u)))
    a, b = (np.asarray(m) for m in jac(v_star, u0))
    n = a.shape[0]
    # Frozen: leaves that read neither the signals nor a leaf that does.
    frozen = {i for i in range(n) if not np.any(b[i])}
    changed = True
    while changed:
        changed = False
        for i in sorted(frozen):
            if any(a[i, j] != 0 for j in range(n) if j not in frozen):
                frozen.discard(i)
                changed = True
    dynamic = [i for i in range(n) if i not in frozen]
    names = _leaf_names(model.state0, set(), "state")

    def reduced(x, u):
        v = v_star.at[jnp.asarray(dynamic)].set(x)
        return f(v, u)

    def out(x):
        return h(v_star.at[jnp.asarray(dynamic)].set(x))

    a_d, b_d = a[np.ix_(dynamic, dynamic)], b[dynamic]
    c_d = np.asarray(jax.grad(out)(v_star[jnp.asarray(dynamic)]))[None, :]
    rng = np.random.default_rng(0)
    scale = max(np.max(np.abs(a_d)), np.max(np.abs(b_d)), 1.0)
    for _ in range(2):
        x = jnp.asarray(rng.normal(size=len(dynamic)))
        u = jnp.asarray(rng.normal(size=2))
        full = np.asarray(jax.jit(reduced)(x, u))
        expected = a_d @ np.asarray(x) + b_d @ np.asarray(u)
        off = np.max(np.abs(full[dynamic] - expected)) / (scale * (1 + np.max(np.abs(full))))
        drift = np.max(np.abs(full[sorted(frozen)] - np.asarray(v_star)[sorted(frozen)]), initial=0)
        value = float(out(x))
        if (
            off > rtol
            or drift > rtol * (1 + np.max(np.abs(np.asarray(v_star))))
            or abs(value - float((c_d @ np.asarray(x))[0])) > rtol * (1 + abs(value))
        ):
            raise NonlinearEstimator(
                f"estimator {kind!r}: its update is not linear in its state and (y, M2) "
                f"(a linear map misses by {off:.2g} relative at a random point)"
            )
    del tree
    return control.ss(
        a_d,
        b_d,
        c_d,
        np.zeros((1, 2)),
        float(loop.params.sample_time),
        inputs=["y", "M2"],
        outputs=["F_hat"],
        states=[names[i] for i in dynamic],
        name=kind,
    )


def _linearisation(loop, model: str = "nominal"):
    from .. import lqr

    plant = loop.config.plant
    params = loop.params.nominal if model == "nominal" else loop.params.plant
    a, b = lqr.linearize(plant, tuple(float(v) for v in params))
    k = np.asarray(loop.params.gain, np.float64).reshape(1, plant.n_states)
    return plant, np.array(a), np.array(b), k


def closed_loop(loop):
    """The linearised frictionless loop under its state feedback, continuous time.

    ``dx/dt = (A - B K) x + B w``, output the state: ``A``, ``B`` the nominal model's
    linearisation at its equilibrium (:func:`jaxftc.lqr.linearize`), ``K`` the loop's gain,
    ``w`` a force added at the plant input (friction, or its compensation error), N. Its poles
    are the LQR design's closed-loop eigenvalues.

    Returns:
        :class:`control.StateSpace` with input ``w`` and the plant's states as outputs.
    """
    import control

    plant, a, b, k = _linearisation(loop)
    n = plant.n_states
    names = list(plant.state_names)
    return control.ss(
        a - b @ k,
        b,
        np.eye(n),
        np.zeros((n, 1)),
        inputs=["w"],
        outputs=names,
        states=names,
        name="closed_loop",
    )


def loop_gain(loop):
    """The linearised loop broken at the plant input: ``L(s) = K (sI - A)^-1 B``, continuous
    time, for margins (``control.stability_margins``) and Bode plots; the loop is
    ``u = -L u``."""
    import control

    plant, a, b, k = _linearisation(loop)
    names = list(plant.state_names)
    return control.ss(
        a, b, k, np.zeros((1, 1)), inputs=["u"], outputs=["Kx"], states=names, name="loop_gain"
    )


def _arrays(sys) -> dict:
    return {
        "A": np.asarray(sys.A),
        "B": np.asarray(sys.B),
        "C": np.asarray(sys.C),
        "D": np.asarray(sys.D),
        "dt": np.float64(0.0 if sys.dt in (None, True) else sys.dt),
        "inputs": np.asarray(sys.input_labels),
        "outputs": np.asarray(sys.output_labels),
        "states": np.asarray(sys.state_labels),
    }


def write_control(loop, kind: str, out) -> list[Path]:
    """Write :func:`statespace` of ``kind`` as ``<kind>.npz``, and :func:`closed_loop` and
    :func:`loop_gain` as ``closed_loop.npz`` and ``loop_gain.npz``, into directory ``out``:
    arrays ``A``, ``B``, ``C``, ``D``, ``dt`` (s; 0 for continuous time) and the names
    ``inputs``, ``outputs``, ``states`` (string arrays; ``numpy.load`` needs no pickle).

    Returns:
        The paths written.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, sys in (
        (kind, statespace(loop, kind)),
        ("closed_loop", closed_loop(loop)),
        ("loop_gain", loop_gain(loop)),
    ):
        path = out / f"{name}.npz"
        np.savez(path, **_arrays(sys))
        paths.append(path)
    return paths


def _channel_linearisation(loop):
    """``(Cy, M2x, M2u)``: the nominal channel's ``y`` and ``M2`` linearised at the
    equilibrium, ``y ~ Cy x``, ``M2 ~ M2x x + M2u u`` (float64; ``M2`` is 0 there)."""
    plant = loop.config.plant
    out = plant_output(plant)
    nominal = _float64(loop.params.nominal)
    x0, u0 = plant.equilibrium(nominal)
    x0 = jnp.asarray(np.asarray(x0, np.float64))
    u0 = jnp.asarray(np.float64(u0))
    n = plant.n_states

    def y(x):
        return out.output(tuple(x[j] for j in range(n)), nominal)

    def m2(x, u):
        return out.m2(tuple(x[j] for j in range(n)), u, nominal)

    cy = np.asarray(jax.grad(y)(x0))[None, :]
    m2x = np.asarray(jax.grad(m2, 0)(x0, u0))[None, :]
    m2u = float(jax.grad(m2, 1)(x0, u0))
    return cy, m2x, m2u


def compensated_loop_gain(loop, kind: str, plant: str = "plant"):
    """The sampled loop with estimator ``kind`` compensating, broken at the plant input, for
    its margins (``control.stability_margins``).

    The frictionless plant linearised at the nominal model's equilibrium and sampled with a
    zero-order hold at ``T`` (``control.sample_system``), the channel ``y``, ``M2`` of the
    nominal model linearised there (what the controller computes), and :func:`statespace` of
    the estimator: with ``v`` the input applied over the sample (to the plant and in ``M2``),
    the output is ``K x_k - F_hat_k``, so that closing ``v = -output`` is the loop
    ``u_k = -K x_k + F_hat_k``. Compare with ``control.sample_system(loop_gain(loop), T)``,
    the loop without compensation.

    On the nominal model (``plant="nominal"``) a channel estimator is invisible to the loop:
    ``y`` and ``M2`` move together as the model says, so it sees no fault and adds nothing,
    and the margins are the uncompensated loop's (to the sampling's ``O(T)``). What it changes
    is the loop with the model's error, which it estimates as friction and compensates: the
    default, the scenario's ``[plant]`` parameters where they differ from ``[nominal]``.

    Args:
        loop: a float64 loop.
        kind: a linear estimator (:data:`LINEAR`).
        plant: ``"plant"``: the plant is the scenario's simulated plant (``[plant]``);
            ``"nominal"``: the nominal model.

    Returns:
        Discrete :class:`control.StateSpace` (``dt = T``), input ``u``, output ``L``; states
        the plant's and the estimator's.
    """
    import control

    if plant not in ("plant", "nominal"):
        raise ValueError(f"plant {plant!r}: 'plant' or 'nominal'")
    model, a, b, _ = _linearisation(loop, plant)
    k = _linearisation(loop)[3]
    sample_time = float(loop.params.sample_time)
    sampled = control.sample_system(control.ss(a, b, np.eye(a.shape[0]), 0), sample_time, "zoh")
    ad, bd = np.asarray(sampled.A), np.asarray(sampled.B)
    est = statespace(loop, kind)
    ae, be, ce = np.asarray(est.A), np.asarray(est.B), np.asarray(est.C)
    cy, m2x, m2u = _channel_linearisation(loop)
    be_y, be_m2 = be[:, :1], be[:, 1:]
    n, m = ad.shape[0], ae.shape[0]
    big_a = np.block([[ad, np.zeros((n, m))], [be_y @ cy + be_m2 @ m2x, ae]])
    big_b = np.vstack([bd, be_m2 * m2u])
    big_c = np.hstack([k, -ce])
    names = [*model.state_names, *(f"{kind}.{s}" for s in est.state_labels)]
    return control.ss(
        big_a,
        big_b,
        big_c,
        np.zeros((1, 1)),
        sample_time,
        inputs=["u"],
        outputs=["L"],
        states=names,
        name=f"loop_gain_{kind}",
    )


class Margins(NamedTuple):
    """Margins of a loop gain ``L`` (the loop closed as ``u = -L u``)."""

    phase_margin: float  # deg, the smallest over the gain crossovers (inf: none)
    crossover: float  # rad/s, the gain crossover of that phase margin (nan: none)
    stability_margin: float  # min |1 + L|: the distance of the Nyquist curve from -1
    at: float  # rad/s, where that minimum is


def margins(loop_gain, low: float = 1e-2, high: float | None = None, points: int = 20_000):
    """Phase and stability margins of a single-input loop gain from its frequency response on a
    dense logarithmic grid (python-control's own ``stability_margins`` solves polynomials,
    which the near-cancelling poles and zeros of an estimator in the loop throw off).

    Args:
        loop_gain: a :class:`control.StateSpace` or transfer function, continuous or discrete.
        low, high: rad/s, the grid (``high`` default: the Nyquist frequency ``pi / dt`` for a
            discrete system, else ``1e4``).
        points: grid points.

    Returns:
        :class:`Margins`.
    """
    discrete = bool(loop_gain.dt) and loop_gain.dt is not True
    if high is None:
        high = math.pi / loop_gain.dt if discrete else 1e4
    w = np.logspace(math.log10(low), math.log10(high), points)
    s = np.exp(1j * w * loop_gain.dt) if discrete else 1j * w
    h = np.asarray(loop_gain(s)).reshape(-1)
    distance = np.abs(1 + h)
    i = int(np.argmin(distance))
    crossings = np.nonzero(np.diff(np.sign(np.abs(h) - 1)))[0]
    if len(crossings) == 0:
        return Margins(math.inf, math.nan, float(distance[i]), float(w[i]))
    phases = [(180 + math.degrees(np.angle(h[j]))) % 360 for j in crossings]
    phases = [p - 360 if p > 180 else p for p in phases]
    j = int(np.argmin(np.abs(phases)))
    return Margins(float(phases[j]), float(w[crossings[j]]), float(distance[i]), float(w[i]))
