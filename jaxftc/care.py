"""The continuous-time algebraic Riccati equation in JAX: a differentiable LQR.

For ``dx/dt = A x + B u`` and the cost ``integral of x^T Q x + u^T R u``, the LQR gain is
``K = R^-1 B^T P`` with ``P`` the stabilising solution of::

    A^T P + P A - P B R^-1 B^T P + Q = 0                                        (CARE)

:func:`solve_care` computes ``P`` with jit- and vmap-able JAX operations (no ordered Schur form,
which JAX lacks), and differentiates it implicitly: the tangent of ``P`` solves a Lyapunov
equation in the closed loop (see :func:`solve_care`), so gradients cost one linear solve and
never unroll the iterations. :func:`lqr_gain` is ``K``; :func:`check_problem` is the NumPy-side
validator for a scenario's or a tuner's ``(A, B, Q, R)``, to run once at the boundary.

The algorithm (Roberts' sign-function method, refined by Newton):

1. The Hamiltonian ``H = [[A, -G], [-Q, -A^T]]``, ``G = B R^-1 B^T``, after the similarity
   ``diag(I, alpha I)`` that balances ``||Q||`` against ``||G||`` (it scales ``P`` by
   ``1/alpha``). Its stable invariant subspace is ``range [I; P]``.
2. ``sign(H)`` by the determinant-scaled Newton iteration ``Z <- (Z / c + c Z^-1) / 2``,
   ``c = |det Z|^(1/2n)`` (Higham, *Functions of Matrices*, SIAM 2008, Alg. 5.14 with
   Eq. 5.33), carried in Byers' symmetric form ``W = J Z`` (R. Byers, "Solving the algebraic
   Riccati equation with the matrix sign function", Linear Algebra Appl. 85, 1987), which keeps
   the iterates exactly Hamiltonian. At most :data:`SIGN_ITERATIONS` steps.
3. ``(sign H + I) [I; P] = 0``, solved for ``P`` in the least-squares sense (SVD of ``2n x n``).
4. :data:`NEWTON_STEPS` Newton-Kleinman steps on the CARE residual (D. L. Kleinman, IEEE TAC 13,
   1968), each a Lyapunov solve, a step kept only when it lowers the residual.

Lyapunov equations are solved in Kronecker form, an ``(n^2, n^2)`` dense linear system: fine for
the plants here (``n <= 8``), ``O(n^6)`` time and ``O(n^4)`` memory beyond that (``n = 20`` is a
``400 x 400`` solve; past ~30 states use a Bartels-Stewart solver instead).
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array, lax

SIGN_ITERATIONS = 60
"""Cap on the Newton sign iterations (determinant scaling converges in 3-7 for the plants and
the random draws of the tests; the cap only bounds a slow run, e.g. Hamiltonian eigenvalues
very close to the imaginary axis)."""

NEWTON_STEPS = 3
"""Newton-Kleinman refinement steps after the sign function (each one Lyapunov solve)."""


def _symmetric(x: Array) -> Array:
    return 0.5 * (x + x.T)


def _exactly_symmetric(x: Array) -> Array:
    """``(x + x^T) / 2`` with its lower triangle copied from the upper, bit for bit."""
    s = _symmetric(x)
    return jnp.triu(s) + jnp.triu(s, 1).T


def _lstsq(m: Array, c: Array) -> Array:
    """``m^+ c`` by the SVD: as accurate as an LU solve here, and it compiles in about half the
    time on CPU (XLA compile time, not run time, dominates at these sizes)."""
    u, s, vt = jnp.linalg.svd(m, full_matrices=False)
    return vt.T @ ((u.T @ c) / s[:, None])


def _lyapunov(ac: Array, c: Array) -> Array:
    """``X`` with ``ac^T X + X ac + c = 0``, by the ``(n^2, n^2)`` Kronecker-form solve.

    Row-major ``vec`` (``reshape``): ``vec(M X N) = (M kron N^T) vec(X)``. Linear in ``c``
    with ``ac`` fixed, and built of products only, so reverse mode can transpose it.
    """
    n = ac.shape[0]
    eye = jnp.eye(n, dtype=ac.dtype)
    op = jnp.kron(ac.T, eye) + jnp.kron(eye, ac.T)
    return -_lstsq(op, c.reshape(n * n, 1)).reshape(n, n)


def _residual(a: Array, g: Array, q: Array, p: Array) -> Array:
    return a.T @ p + p @ a - p @ g @ p + q


def _sign_iteration(w0: Array) -> Array:
    """``J sign(J^-1 w0)`` for symmetric ``w0`` (Byers' form of the scaled Newton iteration).

    With ``Z = J^-1 W`` the Newton step ``Z <- (Z / c + c Z^-1) / 2`` reads
    ``W <- (W / c + c J W^-1 J) / 2``, and ``|det Z| = |det W|``; ``W`` stays symmetric, so its
    inverse and determinant come from one symmetric eigendecomposition.
    """
    two_n = w0.shape[0]
    n = two_n // 2
    eps = jnp.finfo(w0.dtype).eps
    # Quadratic convergence: a relative change of e leaves an error of ~e^2.
    tol = jnp.sqrt(10.0 * two_n * eps)

    def step(carry):
        w, change, k, _ = carry
        lam, vec = jnp.linalg.eigh(w)
        c = jnp.exp(jnp.mean(jnp.log(jnp.abs(lam))))
        w_inv = (vec / lam[None, :]) @ vec.T
        j_w_inv_j = jnp.block([[-w_inv[n:, n:], w_inv[n:, :n]], [w_inv[:n, n:], -w_inv[:n, :n]]])
        w_new = _symmetric(0.5 * (w / c + c * j_w_inv_j))
        new_change = jnp.sum(jnp.abs(w_new - w)) / jnp.sum(jnp.abs(w_new))
        return w_new, new_change, k + 1, change

    def keep_going(carry):
        _, change, k, previous = carry
        # Past the linear phase a change that stops shrinking is rounding: stop there too.
        stagnating = (change < 1e-2) & (change >= previous)
        return (k < SIGN_ITERATIONS) & (change > tol) & ~stagnating

    inf = jnp.asarray(jnp.inf, w0.dtype)
    init = (w0, inf, jnp.asarray(0, jnp.int32), inf)
    return lax.while_loop(keep_going, step, init)[0]


def _inverse_factor(r: Array) -> Array:
    """``F`` with ``R^-1 = F F^T`` for symmetric positive definite ``r`` (eigenvectors scaled)."""
    lam, vec = jnp.linalg.eigh(r)
    return vec / jnp.sqrt(lam)[None, :]


def _solve(a: Array, b: Array, q: Array, r: Array) -> tuple[Array, Array]:
    n = a.shape[0]
    f = _inverse_factor(r)
    bf = b @ f
    g = bf @ bf.T  # B R^-1 B^T

    q_norm, g_norm = jnp.linalg.norm(q), jnp.linalg.norm(g)
    alpha = jnp.where((q_norm > 0) & (g_norm > 0), jnp.sqrt(q_norm / g_norm), 1.0)
    # W = J H for the balanced H = [[A, -alpha G], [-Q / alpha, -A^T]]: symmetric.
    w = _sign_iteration(jnp.block([[-q / alpha, -a.T], [-a, alpha * g]]))
    sign_plus_eye = jnp.concatenate([-w[n:], w[:n]], axis=0) + jnp.eye(2 * n, dtype=a.dtype)
    # (sign H + I) [I; P / alpha] = 0.
    p = _symmetric(alpha * _lstsq(sign_plus_eye[:, n:], -sign_plus_eye[:, :n]))

    def newton(_, carry):
        p, res = carry
        p_new = _symmetric(p + _lyapunov(a - g @ p, res))
        res_new = _residual(a, g, q, p_new)
        better = jnp.linalg.norm(res_new) <= jnp.linalg.norm(res)
        return jnp.where(better, p_new, p), jnp.where(better, res_new, res)

    p, _ = lax.fori_loop(0, NEWTON_STEPS, newton, (p, _residual(a, g, q, p)))
    p = _exactly_symmetric(p)
    return p, f @ (bf.T @ p)


@jax.custom_jvp
def _care(a: Array, b: Array, q: Array, r: Array) -> tuple[Array, Array]:
    """``(P, K)`` for symmetric ``q``, ``r``."""
    return _solve(a, b, q, r)


@_care.defjvp
def _care_jvp(primals, tangents):
    a, b, q, r = primals
    da, db, dq, dr = tangents
    p, k = _care(a, b, q, r)
    f = _inverse_factor(r)
    # d(CARE): Ac^T dP + dP Ac + dA^T P + P dA + dQ - P dG P = 0 with G = B R^-1 B^T,
    # P dG P = P dB K + K^T dB^T P - K^T dR K, Ac = A - B K.
    pdbk = p @ db @ k
    forcing = da.T @ p + p @ da + dq - pdbk - pdbk.T + k.T @ dr @ k
    dp = _symmetric(_lyapunov(a - b @ k, forcing))
    # K = R^-1 B^T P: dK = R^-1 (dB^T P + B^T dP - dR K).
    dk = f @ (f.T @ (db.T @ p + b.T @ dp - dr @ k))
    return (p, k), (dp, dk)


def _as_float(*xs):
    dtype = jnp.result_type(*xs)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    return tuple(jnp.asarray(x, dtype) for x in xs)


def _check_shapes(a, b, q, r) -> None:
    n = a.shape[0] if a.ndim == 2 else -1
    m = b.shape[1] if b.ndim == 2 else -1
    if a.shape != (n, n) or b.shape != (n, m) or q.shape != (n, n) or r.shape != (m, m):
        raise ValueError(
            f"shapes A {a.shape}, B {b.shape}, Q {q.shape}, R {r.shape}: "
            "need A (n, n), B (n, m), Q (n, n), R (m, m)"
        )


def solve_care(a: Array, b: Array, q: Array, r: Array) -> Array:
    """The stabilising solution ``P`` of the CARE (module docstring), differentiable.

    ``q`` and ``r`` are symmetrised (``(q + q^T) / 2``) first, so a derivative with respect to
    one off-diagonal entry is half that with respect to the symmetric pair. Derivatives are
    implicit (:func:`jax.custom_jvp`; reverse mode by transposition): differentiating the CARE,

        Ac^T dP + dP Ac + dA^T P + P dA + dQ - P dB K - K^T dB^T P + K^T dR K = 0,

    with ``K = R^-1 B^T P`` and ``Ac = A - B K`` (Hurwitz, so the Lyapunov equation has one
    solution). Inputs are not checked beyond their shapes (use :func:`check_problem`): on an
    unstabilisable or otherwise unsolvable problem the result is meaningless, not an error.

    Args:
        a: ``A``, shape ``(n, n)``.
        b: ``B``, shape ``(n, m)``.
        q: ``Q``, shape ``(n, n)``, symmetric positive semi-definite.
        r: ``R``, shape ``(m, m)``, symmetric positive definite.

    Returns:
        ``P``, shape ``(n, n)``, exactly symmetric, in the inputs' floating dtype (float32 or
        float64). Accuracy (tests/test_care.py): in float64 the gain is typically within 1e-15
        relative of the exact one and within 1e-10 of ``control.lqr``'s unless ``(A, B)`` is
        nearly uncontrollable (then both solvers err by about ``eps`` times the CARE's
        condition number); in float32 ~1e-7 on the shipped plants.
    """
    a, b, q, r = _as_float(a, b, q, r)
    _check_shapes(a, b, q, r)
    return _care(a, b, _symmetric(q), _symmetric(r))[0]


def lqr_gain(a: Array, b: Array, q: Array, r: Array) -> Array:
    """The LQR gain ``K = R^-1 B^T P`` (``u = -K x``), differentiable in all four arguments.

    Args:
        a: ``A``, shape ``(n, n)``.
        b: ``B``, shape ``(n, m)``.
        q: ``Q``, shape ``(n, n)``, symmetric positive semi-definite.
        r: ``R``, shape ``(m, m)``, symmetric positive definite.

    Returns:
        ``K``, shape ``(m, n)``.
    """
    a, b, q, r = _as_float(a, b, q, r)
    _check_shapes(a, b, q, r)
    return _care(a, b, _symmetric(q), _symmetric(r))[1]


# -- validation (NumPy only: no JAX compile at the boundary) ------------------------------------


def check_problem(a, b, q, r, names: Mapping[str, str] | None = None) -> None:
    """Refuse an LQR problem without a unique stabilising CARE solution, in one line.

    Checks, in order: shapes and finite entries; ``R`` symmetric positive definite; ``Q``
    symmetric positive semi-definite (eigenvalues ``>= -sqrt(eps) ||Q||``); ``(A, B)``
    stabilisable (PBH: no eigenvalue ``lambda`` of ``A`` with ``Re lambda >= 0`` where
    ``rank [A - lambda I, B] < n``); no mode of ``A`` on the imaginary axis unobservable from
    ``Q`` (PBH on ``[A - lambda I; Q^(1/2)]``), since then no stabilising solution exists.
    Ranks count singular values above ``sqrt(eps)`` times the stacked matrix's norm, and
    "``Re lambda >= 0``" and "on the axis" allow ``sqrt(eps) ||A||`` of rounding (a defective
    eigenvalue is only known to about that): a nearly degenerate problem is refused rather
    than solved badly. NumPy only (well under a millisecond for ``n = 8``).

    Args:
        a: ``A``, shape ``(n, n)``.
        b: ``B``, shape ``(n, m)``.
        q: ``Q``, shape ``(n, n)``.
        r: ``R``, shape ``(m, m)``.
        names: labels to use in messages instead of ``"A"``, ``"B"``, ``"Q"``, ``"R"`` (e.g.
            ``{"Q": "controller.state_weight"}``); missing keys keep the symbol.

    Raises:
        ValueError: one line naming the matrix (or pair), what is wrong and the value.
    """
    label = {"A": "A", "B": "B", "Q": "Q", "R": "R", **(names or {})}
    a, b, q, r = (np.asarray(x, np.float64) for x in (a, b, q, r))
    if a.ndim != 2 or b.ndim != 2 or q.ndim != 2 or r.ndim != 2:
        raise ValueError(
            f"{label['A']}, {label['B']}, {label['Q']}, {label['R']} must be matrices, got "
            f"{a.ndim}, {b.ndim}, {q.ndim}, {r.ndim} dimensions"
        )
    n, m = a.shape[0], b.shape[1]
    for key, x, shape in (("A", a, (n, n)), ("B", b, (n, m)), ("Q", q, (n, n)), ("R", r, (m, m))):
        if x.shape != shape:
            raise ValueError(f"{label[key]} has shape {x.shape}, expected {shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{label[key]} has a non-finite entry")
    eps = np.finfo(np.float64).eps
    loose = np.sqrt(eps)

    for key, x in (("R", r), ("Q", q)):
        asymmetry = np.max(np.abs(x - x.T))
        if asymmetry > loose * np.max(np.abs(x)):
            raise ValueError(
                f"{label[key]} is not symmetric: max |{key} - {key}^T| = {asymmetry:.6g}"
            )
    r_min = np.linalg.eigvalsh(0.5 * (r + r.T))[0]
    if not r_min > 10 * m * eps * np.linalg.norm(r, 2):
        raise ValueError(
            f"{label['R']} is not symmetric positive definite: smallest eigenvalue {r_min:.6g}"
        )
    q_eig, q_vec = np.linalg.eigh(0.5 * (q + q.T))
    q_norm = np.max(np.abs(q_eig))
    if q_eig[0] < -loose * q_norm:
        raise ValueError(
            f"{label['Q']} is not symmetric positive semi-definite: smallest eigenvalue "
            f"{q_eig[0]:.6g} (tolerance {-loose * q_norm:.3g})"
        )
    q_half = (q_vec * np.sqrt(np.clip(q_eig, 0.0, None))) @ q_vec.T

    def rank(x):
        s = np.linalg.svd(x, compute_uv=False)
        return int(np.sum(s > loose * max(s[0], np.finfo(np.float64).tiny)))

    axis = loose * np.linalg.norm(a, 2)
    eye = np.eye(n)
    for lam in np.linalg.eigvals(a):
        shifted = a - lam * eye
        if lam.real >= -axis:
            ctrb = rank(np.hstack([shifted, b.astype(complex)]))
            if ctrb < n:
                raise ValueError(
                    f"({label['A']}, {label['B']}) is not stabilisable: eigenvalue "
                    f"{_complex(lam)} of {label['A']} (Re >= 0) is uncontrollable "
                    f"(rank [A - lambda I, B] = {ctrb} < {n})"
                )
        if abs(lam.real) <= axis:
            obsv = rank(np.vstack([shifted, q_half.astype(complex)]))
            if obsv < n:
                raise ValueError(
                    f"({label['Q']}, {label['A']}) has an unobservable mode on the imaginary "
                    f"axis, eigenvalue {_complex(lam)} of {label['A']} "
                    f"(rank [A - lambda I; Q^(1/2)] = {obsv} < {n}): no stabilising solution"
                )


def _complex(z: complex) -> str:
    return f"{z.real:.6g}" if z.imag == 0 else f"{z.real:.6g}{z.imag:+.6g}j"
