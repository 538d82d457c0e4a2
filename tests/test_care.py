"""jaxftc.care: the JAX CARE solver against control.lqr (random draws, closed forms, the shipped
plants), its implicit derivatives against central finite differences, and check_problem's
refusals.

The file is compile-bound (each XLA compile of the solver costs about a second on one core),
so every solve goes through one jitted, vmapped function in batches of :data:`BATCH`: one
compile per problem shape and dtype, shared by the random draws, the closed forms, the plants
and the finite differences.
"""

import functools

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxftc import care, lqr, plants

SHAPES = [(n, m) for n in range(1, 7) for m in (1, 2)]
BATCH = 10  # random draws per shape: 120 systems in all
PLANT_WEIGHTS = {
    "cart_pole": (10.0 * np.eye(4), np.eye(1)),
    "two_mass": (np.diag([10.0, 0.1, 10.0, 0.1]), 10.0 * np.eye(1)),
    "linear_axis": (np.diag([1e10, 1e3]), 1e-2 * np.eye(1)),
}


@jax.jit
@jax.vmap
def _batched_solution(a, b, q, r):
    return care.solve_care(a, b, q, r), care.lqr_gain(a, b, q, r)


def solve_many(a, b, q, r):
    """``(P, K)`` of stacked same-shape problems (leading axis), in padded batches of ``BATCH``."""
    count = len(a)
    pad = -count % BATCH
    stacks = [np.concatenate([x, np.repeat(x[-1:], pad, axis=0)]) for x in (a, b, q, r)]
    parts = [
        _batched_solution(*(x[start : start + BATCH] for x in stacks))
        for start in range(0, count + pad, BATCH)
    ]
    return tuple(np.concatenate([np.asarray(part[j]) for part in parts])[:count] for j in (0, 1))


def solve(a, b, q, r):
    """``(P, K)`` of one problem."""
    p, k = solve_many(*(np.asarray(x)[None] for x in (a, b, q, r)))
    return p[0], k[0]


def _pbh_distance(a, b):
    """Smallest singular value of ``[A - lambda I, B]`` over ``A``'s eigenvalues, relative to
    ``||[A, B]||``: an estimate of the distance to uncontrollability."""
    n = a.shape[0]
    smallest = min(
        np.linalg.svd(np.hstack([a - lam * np.eye(n), b]), compute_uv=False)[-1]
        for lam in np.linalg.eigvals(a)
    )
    return smallest / np.linalg.norm(np.hstack([a, b]), 2)


def _draw(rng, n, m):
    """A random LQR problem: A of random scale (often unstable), B normal, Q = C^T C + 1e-3 I
    with C of random rank, R = L L^T + 0.1 I. Nearly uncontrollable pairs (PBH distance under
    3 %) are redrawn: there the CARE is so ill-conditioned that two good solvers differ by more
    than the 1e-10 asked here (``||P|| ~ 1e8`` and 1e-5 apart at a distance of 1e-4)."""
    while True:
        a = rng.normal(size=(n, n)) * 10.0 ** rng.uniform(-0.5, 0.5)
        b = rng.normal(size=(n, m))
        if _pbh_distance(a, b) > 0.03:
            break
    c = rng.normal(size=(rng.integers(1, n + 1), n))
    q = c.T @ c + 1e-3 * np.eye(n)
    ell = rng.normal(size=(m, m))
    r = ell @ ell.T + 0.1 * np.eye(m)
    return a, b, q, r


def _draws(n, m):
    rng = np.random.default_rng(1000 * n + m)
    return [_draw(rng, n, m) for _ in range(BATCH)]


def _stack(problems):
    return tuple(np.stack(x) for x in zip(*problems, strict=True))


def _relative_residual(a, b, q, r, p):
    g = b @ np.linalg.solve(r, b.T)
    res = a.T @ p + p @ a - p @ g @ p + q
    scale = np.linalg.norm(q) + 2 * np.linalg.norm(a) * np.linalg.norm(p)
    return np.linalg.norm(res) / (scale + np.linalg.norm(p) ** 2 * np.linalg.norm(g))


def _nominal(name):
    plant = plants.get(name)
    return plant, plant.params({p.name: p.default for p in plant.parameters})


@functools.cache
def _plant_problem(name):
    a, b = lqr.linearize(*_nominal(name))
    return (a, b, *PLANT_WEIGHTS[name])


def _lqr_reference(a, b, q, r):
    k, p, _ = control.lqr(a, b, q, r)
    return np.asarray(k), np.asarray(p)


def _relative_error(x, reference):
    return np.linalg.norm(x - reference) / np.linalg.norm(reference)


# -- the solution ------------------------------------------------------------------------------


@pytest.mark.parametrize("n, m", SHAPES)
def test_random_systems_match_control_lqr(n, m):
    a, b, q, r = _stack(_draws(n, m))
    p, k = solve_many(a, b, q, r)
    assert k.shape == (BATCH, m, n) and k.dtype == np.float64
    for i in range(BATCH):
        k_ref, _ = _lqr_reference(a[i], b[i], q[i], r[i])
        assert _relative_error(k[i], k_ref) < 1e-10, i
        assert _relative_residual(a[i], b[i], q[i], r[i], p[i]) < 1e-13, i
        np.testing.assert_array_equal(p[i], p[i].T)  # exactly: downstream may factor it
        assert np.max(np.linalg.eigvals(a[i] - b[i] @ k[i]).real) < 0, i


def test_draws_include_open_loop_unstable_plants():
    """A tuner meets unstable plants (the cart-pole is one): a third of the draws are."""
    unstable = [np.max(np.linalg.eigvals(a).real) > 0 for n, m in SHAPES for a, *_ in _draws(n, m)]
    assert len(unstable) == 120 and sum(unstable) >= 40


SCALAR_CASES = [
    # (a, b, q, r): a = 0, b = 1 is python-control's textbook case, P = sqrt(q r)
    (0.0, 1.0, 4.0, 1.0),
    (0.0, 1.0, 1.0, 4.0),
    (0.0, 1.0, 2.0, 0.5),
    (0.0, 1.0, 1e6, 1e-3),
    (1.0, 1.0, 1.0, 1.0),
    (-2.0, 0.5, 3.0, 0.2),
    (5.0, -2.0, 0.0, 1.0),  # q = 0, a > 0: P = 2 a r / b^2, the pole mirrored to -a
    (0.3, 4.0, 1.0, 9.0),
]


def test_scalar_closed_form():
    """Scalar CARE ``2 a P - b^2 P^2 / r + q = 0``: ``P = r (a + sqrt(a^2 + b^2 q / r)) / b^2``,
    ``K = b P / r``; for ``a = 0``, ``b = 1``: ``P = sqrt(q r)``, ``K = sqrt(q / r)``."""
    a, b, q, r = (np.array(x).reshape(-1, 1, 1) for x in zip(*SCALAR_CASES, strict=True))
    p, k = solve_many(a, b, q, r)
    p_exact = r * (a + np.sqrt(a**2 + b**2 * q / r)) / b**2
    np.testing.assert_allclose(p, p_exact, rtol=1e-13)
    np.testing.assert_allclose(k, b * p_exact / r, rtol=1e-13)
    textbook = a.ravel() == 0
    np.testing.assert_allclose(p[textbook], np.sqrt(q * r)[textbook], rtol=1e-13)
    np.testing.assert_allclose(k[textbook], np.sqrt(q / r)[textbook], rtol=1e-13)


@pytest.mark.parametrize("name", plants.SHIPPED)
def test_shipped_plants_match_control_lqr(name):
    a, b, q, r = _plant_problem(name)
    k_ref, p_ref = _lqr_reference(a, b, q, r)
    p, k = solve(a, b, q, r)
    np.testing.assert_allclose(k, k_ref, rtol=1e-10, atol=1e-10 * np.abs(k_ref).max())
    np.testing.assert_allclose(p, p_ref, rtol=1e-10, atol=1e-10 * np.abs(p_ref).max())
    assert np.max(np.linalg.eigvals(a - b @ k).real) < 0
    if name == "cart_pole":  # docs/model.md's printed gain
        np.testing.assert_allclose(k[0], [-3.1623, -5.3506, -39.686, -7.4483], atol=1e-3)


@pytest.mark.parametrize("name", plants.SHIPPED)
def test_float32(name):
    problem = tuple(np.float32(x) for x in _plant_problem(name))
    p, k = solve(*problem)
    assert p.dtype == k.dtype == np.float32
    k_ref, _ = _lqr_reference(*(np.float64(x) for x in problem))
    assert _relative_error(np.float64(k), k_ref) < 1e-5


def test_shape_mismatch_is_refused():
    with pytest.raises(ValueError, match=r"shapes A \(2, 2\), B \(3, 1\)"):
        care.solve_care(np.eye(2), np.ones((3, 1)), np.eye(2), np.eye(1))


# -- derivatives -------------------------------------------------------------------------------


def _central_difference(problem, i, output=lambda p, k: k, rel_step=1e-6):
    """``d output(P, K) / d problem[i]`` by central differences, entry by entry (all perturbed
    problems solved in batches), shape ``output.shape + problem[i].shape``."""
    x = np.asarray(problem[i], np.float64)
    steps, perturbed = [], []
    for index in np.ndindex(x.shape):
        h = rel_step * max(1.0, abs(x[index]))
        steps.append(h)
        for sign in (1.0, -1.0):
            y = x.copy()
            y[index] += sign * h
            perturbed.append((*problem[:i], y, *problem[i + 1 :]))
    values = output(*solve_many(*_stack(perturbed)))
    steps = np.array(steps).reshape((-1,) + (1,) * (values.ndim - 1))
    d = (values[0::2] - values[1::2]) / (2 * steps)
    return np.moveaxis(d, 0, -1).reshape(values.shape[1:] + x.shape)


def _loss(k):
    """A tuner's scalar of the gain: ``sum K^2``."""
    return jnp.sum(k**2)


@jax.jit
@jax.vmap
def _derivatives(a, b, q, r):
    """``(dK/dA, dK/dB, dK/dQ, dK/dR)`` by forward and by reverse mode, and ``jax.grad`` of
    :func:`_loss`, over a batch: this one compile also checks that derivatives jit and vmap."""
    argnums = (0, 1, 2, 3)
    forward = jax.jacfwd(care.lqr_gain, argnums)(a, b, q, r)
    reverse = jax.jacrev(care.lqr_gain, argnums)(a, b, q, r)
    grad = jax.grad(lambda *x: _loss(care.lqr_gain(*x)), argnums)(a, b, q, r)
    return forward, reverse, grad


@pytest.fixture(scope="module")
def problems():
    """Two random problems, ``n = 4``, ``m = 2``."""
    rng = np.random.default_rng(7)
    return [_draw(rng, 4, 2) for _ in range(2)]


@pytest.fixture(scope="module")
def derivatives(problems):
    """``derivatives[kind][argument][problem]``, kind 0 jacfwd, 1 jacrev, 2 grad of the loss."""
    return jax.tree.map(np.asarray, _derivatives(*_stack(problems)))


@pytest.mark.parametrize("j", [0, 1])
@pytest.mark.parametrize("i, name", list(enumerate("ABQR")))
def test_gain_derivative_matches_central_differences(problems, derivatives, i, name, j):
    fd = _central_difference(problems[j], i)
    forward, reverse = derivatives[0][i][j], derivatives[1][i][j]
    scale = np.abs(fd).max()
    np.testing.assert_allclose(forward, fd, rtol=1e-6, atol=1e-6 * scale, err_msg=name)
    np.testing.assert_allclose(reverse, forward, rtol=1e-12, atol=1e-12 * scale, err_msg=name)


@pytest.mark.parametrize("i, name", list(enumerate("ABQR")))
def test_scalar_loss_gradient_matches_central_differences(problems, derivatives, i, name):
    fd = _central_difference(problems[0], i, lambda p, k: np.sum(k**2, axis=(1, 2)))
    np.testing.assert_allclose(derivatives[2][i][0], fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


def test_symmetric_weight_derivative_matches_control_lqr_differences(problems, derivatives):
    """Against an independent solver: the directional derivative of ``K`` along a symmetric
    ``dQ`` and ``dR`` (where ``control.lqr`` and ``solve_care`` define the same function)."""
    a, b, q, r = problems[0]
    rng = np.random.default_rng(3)
    dq, dr = rng.normal(size=q.shape), rng.normal(size=r.shape)
    dq, dr = dq + dq.T, dr + dr.T
    forward = derivatives[0]
    tangent = np.tensordot(forward[2][0], dq, 2) + np.tensordot(forward[3][0], dr, 2)
    h = 1e-4
    plus = _lqr_reference(a, b, q + h * dq, r + h * dr)[0]
    minus = _lqr_reference(a, b, q - h * dq, r - h * dr)[0]
    fd = (plus - minus) / (2 * h)
    np.testing.assert_allclose(tangent, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


def test_float32_gradient():
    problem = _plant_problem("cart_pole")
    a, b, q, r = (np.float32(x) for x in problem)
    dk_dr = jax.jit(jax.grad(lambda r: care.lqr_gain(a, b, q, r)[0, 2]))(r)
    assert dk_dr.dtype == jnp.float32
    fd = _central_difference(problem, 3, lambda p, k: k[:, 0, 2])
    np.testing.assert_allclose(dk_dr, fd, rtol=1e-4)


def _cart_pole_ab(cart_mass):
    """``A, B`` of the cart-pole at the origin, inside JAX, as functions of the cart mass."""
    plant, nominal = _nominal("cart_pole")
    p = nominal._replace(cart_mass=cart_mass)
    n = plant.n_states

    def f(x, u):
        zero = jnp.zeros_like(u)
        return jnp.stack(plant.vector_field(tuple(x[j] for j in range(n)), u, zero, zero, p))

    x0, u0 = jnp.zeros(n, jnp.float64), jnp.zeros((), jnp.float64)
    return jax.jacfwd(f, 0)(x0, u0), jax.jacfwd(f, 1)(x0, u0).reshape(n, 1)


def _cart_pole_gain(cart_mass):
    a, b = _cart_pole_ab(cart_mass)
    q, r = PLANT_WEIGHTS["cart_pole"]
    return care.lqr_gain(a, b, q, r)[0]


@jax.jit
def _cart_pole_gain_and_derivatives(cart_mass):
    return (
        _cart_pole_gain(cart_mass),
        jax.jacfwd(_cart_pole_gain)(cart_mass),
        jax.jacrev(_cart_pole_gain)(cart_mass),
    )


def test_gain_derivative_through_the_linearisation():
    mass = 1.0
    k, dk, dk_reverse = (np.asarray(x) for x in _cart_pole_gain_and_derivatives(mass))
    np.testing.assert_allclose(k, _lqr_reference(*_plant_problem("cart_pole"))[0][0], rtol=1e-10)
    h = 1e-6
    k_plus, k_minus = (
        np.asarray(_cart_pole_gain_and_derivatives(x)[0]) for x in (mass + h, mass - h)
    )
    fd = (k_plus - k_minus) / (2 * h)
    scale = np.abs(fd).max()
    np.testing.assert_allclose(dk, fd, rtol=1e-6, atol=1e-6 * scale)
    np.testing.assert_allclose(dk_reverse, dk, rtol=1e-12, atol=1e-12 * scale)

    # and against control.lqr on lqr.linearize's A, B, with a larger step (its noise ~1e-13)
    def reference(cart_mass):
        plant, nominal = _nominal("cart_pole")
        a, b = lqr.linearize(plant, nominal._replace(cart_mass=cart_mass))
        return _lqr_reference(a, b, *PLANT_WEIGHTS["cart_pole"])[0][0]

    h = 1e-4
    fd_ref = (reference(mass + h) - reference(mass - h)) / (2 * h)
    np.testing.assert_allclose(dk, fd_ref, rtol=1e-6, atol=1e-6 * scale)


# -- check_problem -----------------------------------------------------------------------------


@pytest.mark.parametrize("name", plants.SHIPPED)
def test_check_problem_accepts_every_shipped_plant(name):
    care.check_problem(*_plant_problem(name))


def test_check_problem_accepts_the_random_draws():
    for n, m in SHAPES:
        for problem in _draws(n, m):
            care.check_problem(*problem)


STABLE = (np.diag([-1.0, -2.0]), np.array([[0.0], [1.0]]), np.eye(2), np.eye(1))


@pytest.mark.parametrize(
    "replace, match",
    [
        ({3: np.zeros((1, 1))}, r"^R is not symmetric positive definite: smallest eigenvalue 0$"),
        ({3: -np.eye(1)}, r"^R is not symmetric positive definite: smallest eigenvalue -1$"),
        ({2: np.diag([1.0, -0.5])}, r"^Q is not symmetric positive semi-definite: smallest "),
        ({2: np.array([[1.0, 1.0], [0.0, 1.0]])}, r"^Q is not symmetric: max \|Q - Q\^T\| = 1$"),
        ({0: np.diag([1.0, -1.0])}, r"^\(A, B\) is not stabilisable: eigenvalue 1 of A"),
        (
            {0: np.array([[0.0, 1.0], [-1.0, 0.0]]), 2: np.zeros((2, 2))},
            r"^\(Q, A\) has an unobservable mode on the imaginary axis, eigenvalue 0\+1j",
        ),
        ({1: np.ones((3, 1))}, r"^B has shape \(3, 1\), expected \(2, 1\)$"),
        ({2: np.full((2, 2), np.nan)}, r"^Q has a non-finite entry$"),
    ],
)
def test_check_problem_refusals(replace, match):
    args = [replace.get(i, x) for i, x in enumerate(STABLE)]
    with pytest.raises(ValueError, match=match) as info:
        care.check_problem(*args)
    assert "\n" not in str(info.value)


def test_check_problem_allows_rounding_in_q():
    """``Q = C^T C`` rounded a little below zero is still PSD (tolerance ``sqrt(eps) ||Q||``)."""
    care.check_problem(*STABLE[:2], np.diag([1.0, -1e-12]), STABLE[3])
    care.check_problem(*STABLE[:2], np.zeros((2, 2)), STABLE[3])  # Q = 0 with A stable


def test_check_problem_uses_the_given_names():
    with pytest.raises(ValueError, match=r"^controller.input_weight is not symmetric positive"):
        care.check_problem(*STABLE[:3], -np.eye(1), names={"R": "controller.input_weight"})


def test_check_problem_names_the_uncontrollable_eigenvalue():
    a = np.diag([-1.0, 0.5, -3.0])
    b = np.array([[1.0], [0.0], [1.0]])
    with pytest.raises(ValueError, match=r"eigenvalue 0\.5 of A \(Re >= 0\) is uncontrollable"):
        care.check_problem(a, b, np.eye(3), np.eye(1))
    # an uncontrollable but stable mode is fine (stabilisable)
    care.check_problem(np.diag([-1.0, -0.5]), np.array([[1.0], [0.0]]), np.eye(2), np.eye(1))
