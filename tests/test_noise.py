"""The rollout's per-sample draws against jax.random itself (they must be the same bits)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxftc
from jaxftc import noise


def _reference(key, k, n):
    return jax.random.normal(jax.random.fold_in(key, k), (n,), jnp.float32)


@pytest.mark.parametrize("n", [1, *(pytest.param(n, marks=pytest.mark.slow) for n in (5, 8))])
def test_step_normals_are_bit_identical_to_jax_random(n):
    keys = jax.random.split(jax.random.key(123), 32)
    assert noise.fast_path_available(keys[0])
    # Sample indices across the uint32 range, including the top bit.
    ks = jnp.asarray(np.r_[np.arange(0, 300), [2**16, 2**31 - 1, 2**31, 2**32 - 1]], jnp.uint32)
    both = (None, 0)
    ref = jax.jit(jax.vmap(jax.vmap(lambda key, k: _reference(key, k, n), both), (0, None)))
    got = jax.jit(
        jax.vmap(jax.vmap(lambda key, k: jnp.stack(noise.step_normals(key, k, n)), both), (0, None))
    )
    a, b = np.asarray(ref(keys, ks)), np.asarray(got(keys, ks))
    assert a.dtype == b.dtype == np.float32
    np.testing.assert_array_equal(a.view(np.uint32), b.view(np.uint32))
    # Not vacuous: the draws are standard normal.
    assert abs(a.mean()) < 0.02 and abs(a.std() - 1.0) < 0.02


def test_threefry_hash_matches_the_jax_primitive():
    from jax.extend.random import threefry2x32_p

    rng = np.random.default_rng(0)
    k1, k2, x1, x2 = (
        jnp.asarray(rng.integers(0, 2**32, 1000, dtype=np.uint64), jnp.uint32) for _ in range(4)
    )
    want = threefry2x32_p.bind(k1, k2, x1, x2)
    got = jax.jit(noise.threefry2x32)(k1, k2, x1, x2)
    for w, g in zip(want, got, strict=True):
        np.testing.assert_array_equal(np.asarray(w), np.asarray(g))


def test_other_key_implementations_fall_back_to_jax_random():
    key = jax.random.key(7, impl="rbg")
    assert not noise.fast_path_available(key)
    got = jnp.stack(noise.step_normals(key, jnp.uint32(3), 5))
    np.testing.assert_array_equal(np.asarray(got), np.asarray(_reference(key, jnp.uint32(3), 5)))


@pytest.mark.slow
def test_rollout_noise_is_the_documented_jax_random_expression():
    """The per-step stream is normal(fold_in(key, k), (5,)) scaled by the configured stds."""
    loop = jaxftc.build(
        jaxftc.Scenario().with_overrides(
            {
                "simulation.duration": 0.05,
                "compensator.switch_on": 0.0,
                "noise.state_std": [1e-3, 2e-3, 3e-3, 4e-3],
            }
        )
    )
    key = jax.random.key(5)
    traj, _ = jax.jit(jaxftc.rollout)(loop, key)
    ks = jnp.arange(loop.config.n_steps, dtype=jnp.uint32)
    draw = np.asarray(jax.vmap(lambda k: _reference(key, k, 5))(ks), np.float64)
    std = np.asarray(loop.params.noise_std)
    measured_noise = np.asarray(traj.measured_state) - np.asarray(traj.state)
    np.testing.assert_allclose(measured_noise, draw[:, :4] * std, rtol=0, atol=1e-15)
    np.testing.assert_allclose(
        np.asarray(traj.disturbance),
        draw[:, 4] * float(loop.params.disturbance_std),
        rtol=0,
        atol=1e-15,
    )
