"""LQR: jacfwd linearisation against docs/model.md's hand-written A, B; gain against control.lqr."""

import dataclasses

import control
import numpy as np

from jaxftc import lqr
from jaxftc.plants import CartPole
from jaxftc.plants import cart_pole as plant

NOMINAL = plant.CartPoleParams(1.0, 0.1, 0.3, 9.81)


def hand_ab(M=1.0, m=0.1, L=0.3, g=9.81):
    A = np.array(
        [[0, 1, 0, 0], [0, 0, -m * g / M, 0], [0, 0, 0, 1], [0, 0, (M + m) * g / (M * L), 0]]
    )
    B = np.array([[0], [1 / M], [0], [-1 / (M * L)]])
    return A, B


@dataclasses.dataclass(frozen=True)
class _Shifted(CartPole):
    """The cart-pole linearised at cart position 3.7 m instead of the origin."""

    def equilibrium(self, p):
        return np.array([3.7, 0.0, 0.0, 0.0]), 0.0


def test_linearisation_matches_the_hand_form():
    A, B = lqr.linearize(CartPole(), NOMINAL)
    Ah, Bh = hand_ab()
    np.testing.assert_allclose(A, Ah, atol=1e-12)
    np.testing.assert_allclose(B, Bh, atol=1e-12)
    # independent of the cart position (paper Sec. 4)
    A2, B2 = lqr.linearize(_Shifted(), NOMINAL)
    np.testing.assert_allclose(A2, Ah, atol=1e-12)


def test_gain_equals_control_lqr_on_the_hand_a_b():
    K, poles = lqr.gain(CartPole(), NOMINAL, [10.0] * 4, 1.0)
    Ah, Bh = hand_ab()
    Kref, _, _ = control.lqr(Ah, Bh, 10 * np.eye(4), np.eye(1))
    np.testing.assert_allclose(K, np.asarray(Kref).ravel(), rtol=1e-10)
    # docs/model.md's printed values
    np.testing.assert_allclose(K, [-3.1623, -5.3506, -39.686, -7.4483], atol=1e-3)


def test_closed_loop_is_stable_with_the_model_md_poles():
    K, poles = lqr.gain(CartPole(), NOMINAL, [10.0] * 4, 1.0)
    Ah, Bh = hand_ab()
    eig = np.linalg.eigvals(Ah - Bh @ K[None, :])
    assert np.all(eig.real < 0)
    expected = np.array([-13.49, -2.454 + 1.044j, -2.454 - 1.044j, -1.078])
    np.testing.assert_allclose(np.sort_complex(eig), np.sort_complex(expected), atol=2e-3)
    np.testing.assert_allclose(np.sort_complex(poles), np.sort_complex(eig), atol=1e-8)


def test_scalar_lqr_closed_form():
    """python-control's textbook case applied through the same call: S = sqrt(QR), K = S/R."""
    K, S, _ = control.lqr(np.zeros((1, 1)), np.ones((1, 1)), 4.0, 1.0)
    np.testing.assert_allclose(S, 2.0)
    np.testing.assert_allclose(K, 2.0)


def test_gain_is_control_lqr_on_every_plant_and_weight():
    """jaxftc.lqr.gain solves the Riccati equation with SciPy (no python-control import);
    python-control's own lqr on the same linearisation gives the same gain and poles."""
    import jaxftc.plants as plants

    rng = np.random.default_rng(3)
    for name in plants.SHIPPED:  # not plants.names(): tests register others
        model = plants.get(name)
        nominal = tuple(q.default for q in model.parameters)
        a, b = lqr.linearize(model, nominal)
        n = model.n_states
        for _ in range(3):
            q_diag = 10.0 ** rng.uniform(-2, 3, n)
            r = 10.0 ** rng.uniform(-3, 1)
            K, poles = lqr.gain(model, nominal, q_diag, r)
            Kref, _, poles_ref = control.lqr(a, b, np.diag(q_diag), r)
            np.testing.assert_allclose(K, np.asarray(Kref).ravel(), rtol=1e-12, atol=0)
            np.testing.assert_allclose(
                np.sort_complex(poles), np.sort_complex(poles_ref), rtol=1e-10
            )
            assert np.all(poles.real < 0)
        # A full (non-diagonal) Q as well.
        m = rng.normal(size=(n, n))
        q_full = m @ m.T + np.eye(n)
        K, _ = lqr.gain(model, nominal, q_full, 0.5)
        Kref, _, _ = control.lqr(a, b, q_full, 0.5)
        np.testing.assert_allclose(K, np.asarray(Kref).ravel(), rtol=1e-12, atol=0)
