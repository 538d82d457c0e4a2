"""The ``counter`` noise stream (jaxftc.noise): its inverse CDF against scipy, its draws' law
against N(0, 1) (moments, tails, KS / Cramer-von Mises / Anderson-Darling), their
independence (serial, across words, across neighbouring seeds and split keys), their
reproducibility, and the rollout's use of them.

Every statistical check has a stated threshold: a statistic's sampling std under the null
hypothesis times ``Z`` (5; a correct generator exceeds it with probability 6e-7 per check), or a
p-value above ``ALPHA`` (1e-3). Seeds are fixed, so the outcome is deterministic.
"""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.special
import scipy.stats

import jaxftc
from jaxftc import noise

Z = 5.0
ALPHA = 1e-3
N_WORDS = 5  # the cart-pole's n + 1 values per sample
N_SAMPLES = 800_000  # 4e6 values


@jax.jit
@partial(jax.vmap, in_axes=(None, 0))
def _draw(key, k):
    return jnp.stack(noise.counter_normals(noise.counter_key(key), k, N_WORDS))


def _draws(key, ks):
    """``(len(ks), N_WORDS)`` float32 draws of ``key`` at sample indices ``ks``, as float64."""
    return np.asarray(_draw(key, jnp.asarray(ks, jnp.uint32)), np.float64)


@pytest.fixture(scope="module")
def sample():
    return _draws(jax.random.key(20261214), np.arange(N_SAMPLES))


def test_inverse_cdf_matches_scipy_on_every_value():
    """All 2**23 uniforms: p is the midpoint grid, z = ndtri(p) within 2e-6, odd, increasing."""
    m = np.arange(2**23, dtype=np.uint32)
    q = np.asarray(jax.jit(noise.counter_uniform)(jnp.asarray(m << np.uint32(9))), np.float64)
    p = (2.0 * m + 1.0) * 2.0**-24
    np.testing.assert_array_equal(q, p - 0.5)
    z = np.asarray(jax.jit(noise.normal_quantile)(jnp.asarray(q, jnp.float32)), np.float64)
    ref = scipy.special.ndtri(p)
    assert np.max(np.abs(z - ref)) < 2e-6
    np.testing.assert_array_equal(z, -z[::-1])
    assert np.all(np.diff(z) > 0)
    # The low 9 bits do not matter; the top bits do.
    bits = jnp.asarray([0, 511, 2**31, 2**32 - 1], jnp.uint32)
    got = np.asarray(noise.counter_uniform(bits), np.float64)
    np.testing.assert_array_equal(got, [p[0] - 0.5, p[0] - 0.5, 0.5 * 2.0**-23, p[-1] - 0.5])


def test_moments_are_those_of_a_standard_normal(sample):
    z = sample.ravel()
    n = z.size
    assert abs(z.mean()) < Z * np.sqrt(1 / n)
    assert abs(z.var() - 1) < Z * np.sqrt(2 / n)
    assert abs(scipy.stats.skew(z)) < Z * np.sqrt(6 / n)
    assert abs(scipy.stats.kurtosis(z)) < Z * np.sqrt(24 / n)
    # Each word on its own (a word-dependent bias would cancel in the pool).
    m = sample.shape[0]
    assert np.all(np.abs(sample.mean(0)) < Z * np.sqrt(1 / m))
    assert np.all(np.abs(sample.var(0) - 1) < Z * np.sqrt(2 / m))


@pytest.mark.parametrize("a", [1.0, 2.0, 3.0, 4.0])
def test_tail_probabilities_match_scipy(sample, a):
    z = sample.ravel()
    p = 2 * scipy.stats.norm.sf(a)
    count = int(np.sum(np.abs(z) > a))
    assert abs(count - z.size * p) < Z * np.sqrt(z.size * p * (1 - p))
    # Both tails alike.
    upper = int(np.sum(z > a))
    assert abs(upper - count / 2) < Z * np.sqrt(count / 4)


def test_goodness_of_fit_to_the_standard_normal(sample):
    z = sample.ravel()
    assert scipy.stats.kstest(z, "norm").pvalue > ALPHA
    assert scipy.stats.cramervonmises(z[:1_000_000], "norm").pvalue > ALPHA
    assert scipy.stats.anderson(z[:1_000_000], "norm", method="interpolate").pvalue > ALPHA
    # Each word, and a small sample that a coarse grid or bias would already fail.
    for j in range(N_WORDS):
        assert scipy.stats.kstest(sample[:, j], "norm").pvalue > ALPHA


def _corr(a, b):
    return float(np.corrcoef(a, b)[0, 1])


def test_no_serial_correlation(sample):
    """Lags 1..10 along the samples k of each word, along the counter c = k n + j, and of the
    squares (a dependence in magnitude)."""
    m = sample.shape[0]
    flat = sample.ravel()
    for lag in range(1, 11):
        for j in range(N_WORDS):
            assert abs(_corr(sample[:-lag, j], sample[lag:, j])) < Z / np.sqrt(m - lag)
        assert abs(_corr(flat[:-lag], flat[lag:])) < Z / np.sqrt(flat.size - lag)
        sq = flat**2
        assert abs(_corr(sq[:-lag], sq[lag:])) < Z / np.sqrt(flat.size - lag)


def test_no_correlation_between_the_words_of_a_sample(sample):
    m = sample.shape[0]
    c = np.corrcoef(sample.T)
    off = c[~np.eye(N_WORDS, dtype=bool)]
    assert np.all(np.abs(off) < Z / np.sqrt(m))
    c2 = np.corrcoef((sample**2).T)[~np.eye(N_WORDS, dtype=bool)]
    assert np.all(np.abs(c2) < Z / np.sqrt(m))


@pytest.mark.slow
@pytest.mark.parametrize("keys", ["seeds", "split"])
def test_neighbouring_keys_are_independent(keys):
    """Runs of consecutive seeds (key_data (0, s) and (0, s + 1)) or of consecutive split keys:
    no correlation at the same or nearby samples, and no more shared 32-bit hashes than a
    random function gives."""
    n_keys, m = 32, 20_000
    ks = jnp.arange(m, dtype=jnp.uint32)
    if keys == "seeds":
        key_list = jax.vmap(jax.random.key)(jnp.arange(n_keys, dtype=jnp.uint32))
    else:
        key_list = jax.random.split(jax.random.key(3), n_keys)
    z = np.stack([_draws(key, ks) for key in key_list]).reshape(n_keys, -1)
    size = z.shape[1]
    for lag in (0, 1, N_WORDS):
        a, b = z[:-1, : size - lag], z[1:, lag:]
        per_pair = [_corr(x, y) for x, y in zip(a, b, strict=True)]
        assert np.max(np.abs(per_pair)) < Z / np.sqrt(size - lag)
        pooled = float(np.mean(a * b))  # each pair's std 1 / sqrt(size), pairs near independent
        assert abs(pooled) < Z / np.sqrt(a.size)
    # Shared hashes: a random 32-bit function shares size**2 / 2**32 (0.5) per pair on average.
    runs = jax.vmap(noise.counter_key)(key_list)
    c = jnp.arange(size, dtype=jnp.uint32)
    bits = np.asarray(jax.vmap(lambda s0, s1: noise.counter_bits((s0, s1), c))(*runs))
    shared = [np.intersect1d(x, y).size for x, y in zip(bits[:-1], bits[1:], strict=True)]
    expected = (n_keys - 1) * size**2 / 2**32
    assert sum(shared) < expected + Z * np.sqrt(expected)


def test_the_key_schedule_is_what_separates_neighbouring_seeds():
    """The check above can fail: hashing with the raw key words (0, s), not counter_key's
    constants, makes seeds 0 and 1 share almost every value (c ^ 0 and c ^ 1 run over the same
    counters)."""
    c = jnp.arange(100_000, dtype=jnp.uint32)
    raw = [np.asarray(noise.counter_bits((jnp.uint32(s), jnp.uint32(0)), c)) for s in (0, 1)]
    assert np.intersect1d(*raw).size > 99_000
    mixed = [
        np.asarray(noise.counter_bits(noise.counter_key(jax.random.key(s)), c)) for s in (0, 1)
    ]
    assert np.intersect1d(*mixed).size < 20


def test_values_depend_only_on_key_sample_and_word():
    """The same (key, k, j) gives the same bits eagerly, under jit, under vmap over keys or
    samples, and inside scans of different lengths."""
    keys = jax.random.split(jax.random.key(11), 3)
    ks = np.array([0, 1, 7, 49, 2**20, 2**32 // N_WORDS - 1], np.uint32)

    def one(key, k):
        return jnp.stack(noise.counter_normals(noise.counter_key(key), k, N_WORDS))

    eager = np.stack([[np.asarray(one(key, jnp.uint32(k))) for k in ks] for key in keys])
    by_key = np.stack([jax.jit(jax.vmap(one, (0, None)))(keys, jnp.uint32(k)) for k in ks], 1)
    by_k = np.stack([jax.jit(jax.vmap(one, (None, 0)))(key, jnp.asarray(ks)) for key in keys])
    for got in (by_key, by_k):
        np.testing.assert_array_equal(got.view(np.uint32), eager.view(np.uint32))

    def scanned(key, length):
        run = noise.counter_key(key)  # once per run, as the rollout does

        def step(c, k):
            return c, jnp.stack(noise.counter_normals(run, k, N_WORDS))

        return jax.lax.scan(step, 0, jnp.arange(length, dtype=jnp.uint32))[1]

    short = np.asarray(jax.jit(scanned, static_argnums=1)(keys[0], 50))
    long = np.asarray(jax.jit(jax.vmap(scanned, (0, None)), static_argnums=1)(keys, 120))
    np.testing.assert_array_equal(short.view(np.uint32), long[0, :50].view(np.uint32))
    np.testing.assert_array_equal(long[0, 49].view(np.uint32), eager[0, 3].view(np.uint32))
    # Not vacuous: 1800 values, all different but for grid collisions (0.2 expected).
    assert len(np.unique(long)) > 1790


def _noise_loop(duration, dtype=None):
    return jaxftc.build(
        jaxftc.Scenario().with_overrides(
            {
                "simulation.duration": duration,
                "compensator.switch_on": 0.0,
                "noise.state_std": [1e-3, 2e-3, 3e-3, 4e-3],
            }
        ),
        dtype,
    ).with_config(noise_stream="counter")


@pytest.mark.slow
def test_rollout_noise_is_the_counter_stream_with_the_configured_std():
    """measured - true state = draw * std per state, disturbance = draw * its std (float64 run
    of float32 draws), the same for any horizon and batch; its std is the configured one."""
    loop, long_loop = _noise_loop(0.25), _noise_loop(0.5)
    keys = jax.random.split(jax.random.key(5), 64)
    traj, _ = jax.jit(jax.vmap(jaxftc.rollout, (None, 0)))(loop, keys)
    n = loop.config.n_steps
    draw = np.stack([_draws(key, np.arange(n)) for key in keys[:2]])
    std = np.asarray(loop.params.noise_std)
    measured_noise = np.asarray(traj.measured_state) - np.asarray(traj.state)
    np.testing.assert_allclose(measured_noise[:2], draw[..., :4] * std, rtol=0, atol=1e-15)
    dist_std = float(loop.params.disturbance_std)
    np.testing.assert_allclose(np.asarray(traj.disturbance)[:2], draw[..., 4] * dist_std, atol=0)
    # Another horizon and a batch of one: the same noise at the same samples.
    traj_long, _ = jax.jit(jaxftc.rollout)(long_loop, keys[1])
    noise_long = np.asarray(traj_long.measured_state) - np.asarray(traj_long.state)
    np.testing.assert_allclose(noise_long[:n], measured_noise[1], rtol=0, atol=1e-15)
    # The std per state (and the disturbance's) over 64 runs x 250 samples.
    count = measured_noise.shape[0] * measured_noise.shape[1]
    got = measured_noise.reshape(count, 4).std(0) / std
    assert np.all(np.abs(got - 1) < Z / np.sqrt(2 * count))
    got_d = np.asarray(traj.disturbance).std() / dist_std
    assert abs(got_d - 1) < Z / np.sqrt(2 * count)


@pytest.mark.slow
def test_rollout_with_counter_noise_is_differentiable_and_float32_sees_the_same_draws():
    loop64, loop32 = _noise_loop(0.1), _noise_loop(0.1, "float32")
    key = jax.random.key(2)
    grad = jax.jit(jax.grad(lambda lp: jaxftc.rollout_metrics(lp, key).tracking_rmse))(loop64)
    g = np.asarray(grad.params.gain)
    assert np.all(np.isfinite(g)) and np.any(g != 0)
    t64, _ = jax.jit(jaxftc.rollout)(loop64, key)
    t32, _ = jax.jit(jaxftc.rollout)(loop32, key)
    d64 = np.asarray(t64.disturbance)
    d32 = np.asarray(t32.disturbance)
    assert d32.dtype == np.float32
    np.testing.assert_allclose(d32, d64, rtol=2e-7)


@pytest.mark.slow
def test_counter_and_per_step_give_the_same_closed_loop_statistics():
    """Mean tracking and estimate RMSE over 96 runs of each stream agree within Z standard
    errors of their difference (different realisations of the same noise law)."""
    loop = jaxftc.build(
        jaxftc.Scenario().with_overrides({"simulation.duration": 1.0, "compensator.switch_on": 0.5})
    )
    keys = jax.random.split(jax.random.key(8), 96)
    run = jax.jit(jax.vmap(jaxftc.rollout_metrics, (None, 0)))
    a = run(loop, keys)
    b = run(loop.with_config(noise_stream="counter"), keys)
    for field in ("tracking_rmse", "tracking_rmse_before", "friction_estimate_rmse"):
        x, y = np.asarray(getattr(a, field)), np.asarray(getattr(b, field))
        se = np.sqrt(x.var(ddof=1) / x.size + y.var(ddof=1) / y.size)
        assert abs(x.mean() - y.mean()) < Z * se, field
        assert np.all(x != y)  # not vacuous: different realisations
