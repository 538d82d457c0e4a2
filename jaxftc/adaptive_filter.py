"""NLGA adaptive filter: least squares with forgetting factor (paper Eq. 11-12, docs/model.md).

Continuous-time filter, for the decoupled output ``y = xbar`` with ``dy/dt = M1 f + M2``::

    d/dt M1f = -lam M1f + M1      d/dt M2f = -lam M2f + M2      d/dt yf = -lam yf + y
    N^2 = 1 + M1f^2,   eps = (y - M1f fhat - M2f - lam yf) / N^2
    d/dt P    = beta P - P^2 M1f^2 / N^2,   P(0) = P0 > 0,   optionally P <= P_max
    d/dt fhat = P eps M1f,                 fhat(0) = 0

Discretisation at the sample time ``T``. At sample ``k`` the three low-pass filters are first
brought from ``t_{k-1}`` to ``t_k`` exactly: ``M1`` and ``M2`` held over the sample (zero-order
hold, as the input ``u`` is), the output ``y`` linear between its samples (first-order hold:
``y`` is a state, it does not jump). With that, ``y - lam yf - M2f = M1f f`` holds exactly at the
samples for a constant fault, so the estimate has no sampling bias. Then ``P`` and ``fhat`` are
integrated over ``[t_k, t_{k+1}]`` exactly with their coefficients frozen at ``t_k``: the
logistic ``P`` equation has a closed form, and ``fhat`` is linear in itself with rate
``k = P M1f^2 / N^2``. This is unconditionally stable in ``beta``, ``lam`` and ``T``, so
gradient-based tuning can explore large gains without the filter blowing up.

The component is an optax-style pair of pure functions, :func:`init` and :func:`update`, over a
:class:`FilterState`; :func:`run` applies it to a recorded stream and :func:`run_batch` to many
streams at once (the fast path on CPU: time-major, a lean loop state, a cheaper but equally
accurate ``(1 - exp(-z)) / z``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array


class FilterParams(NamedTuple):
    """Design gains of the adaptive filter."""

    forgetting_factor: Array  # beta > 0, 1/s
    bandwidth: Array  # lam > 0, rad/s (low-pass filters 1/(s + lam))
    initial_covariance: Array  # P0 > 0
    max_covariance: Array  # P_max; inf = no bound


class FilterState(NamedTuple):
    """Filter state between samples: filtered signals at the last sample, the last sample's
    inputs (held/interpolated over the next one), covariance and fault estimate."""

    m1_filtered: Array
    m2_filtered: Array
    output_filtered: Array
    covariance: Array
    fault_estimate: Array  # fhat; the friction estimate is -fhat
    last_m1: Array
    last_m2: Array
    last_output: Array
    started: Array  # 0 before the first sample, 1 after


class FilterCoefficients(NamedTuple):
    """Per-sample constants of the discretised filter (computed once per rollout)."""

    bandwidth: Array
    decay: Array  # exp(-lam T)
    gain: Array  # (1 - exp(-lam T)) / lam: response to a held input
    ramp_gain: Array  # response to an input rising by 1 over the sample
    growth: Array  # exp(beta T)
    growth_integral: Array  # (exp(beta T) - 1) / beta
    sample_time: Array
    max_covariance: Array


def discretize(params: FilterParams, sample_time: Array) -> FilterCoefficients:
    """Constants of the exact-over-a-sample discretisation at sample time ``T`` (s)."""
    lam, beta = params.bandwidth, params.forgetting_factor
    decay = jnp.exp(-lam * sample_time)
    gain = -jnp.expm1(-lam * sample_time) / lam
    # int_0^T exp(-lam (T - s)) s / T ds
    ramp_gain = gain - (1.0 - decay * (1.0 + lam * sample_time)) / (lam**2 * sample_time)
    return FilterCoefficients(
        bandwidth=lam,
        decay=decay,
        gain=gain,
        ramp_gain=ramp_gain,
        growth=jnp.exp(beta * sample_time),
        growth_integral=jnp.expm1(beta * sample_time) / beta,
        sample_time=jnp.asarray(sample_time, decay.dtype),
        max_covariance=jnp.asarray(params.max_covariance, decay.dtype),
    )


def init(params: FilterParams) -> FilterState:
    """Initial state: filters at rest, ``P = P0``, ``fhat = 0``."""
    p0 = jnp.asarray(params.initial_covariance)
    zero = jnp.zeros_like(p0)
    return FilterState(zero, zero, zero, p0, zero, zero, zero, zero, zero)


def _one_minus_exp_over_fast(z: Array) -> Array:
    """``(1 - exp(-z)) / z`` for ``z >= 0``, smooth through ``z = 0``, within 4 ulp of the exact
    value (``tests/test_filter.py``) at about half the cost of ``-expm1(-z) / z`` on CPU
    (XLA's vectorised ``expm1`` costs about two ``exp``).

    Below ``1e-4`` the same three-term series; on ``[1e-4, 1/2)`` its Taylor polynomial, of the
    degree that makes the truncation error below one ulp of the dtype (``0.5^(d+1) / (d+2)!``:
    7 in float32, 13 in float64); from ``1/2`` on ``(1 - exp(-z)) / z``, where ``1 - exp(-z)``
    cancels at most ~1.3 bits.
    """
    degree = 7 if jnp.finfo(z.dtype).bits <= 32 else 13
    series = z < 1e-4
    taylor = z < 0.5
    poly = jnp.full_like(z, (-1.0) ** degree / math.factorial(degree + 1))
    for k in range(degree - 1, -1, -1):
        poly = poly * z + (-1.0) ** k / math.factorial(k + 1)
    safe = jnp.where(taylor, 1.0, z)
    tail = (1.0 - jnp.exp(-safe)) / safe
    return jnp.where(series, 1.0 - 0.5 * z + z * z / 6.0, jnp.where(taylor, poly, tail))


def update(
    state: FilterState, output: Array, m1: Array, m2: Array, coeffs: FilterCoefficients
) -> FilterState:
    """Advance the filter over one sample.

    Args:
        state: state at the start of the sample.
        output: measured decoupled output ``y`` at the sample (paper Eq. 13), m/s.
        m1: ``M1`` at the sample (paper Eq. 14).
        m2: ``M2`` at the sample, with the input applied over it (paper Eq. 15).
        coeffs: from :func:`discretize`.

    Returns:
        The state at the next sample.
    """
    # Filters from the previous sample to this one (nothing to do at the first sample).
    m1f, m2f, yf, cov_next, fhat_next = _advance(
        (state.m1_filtered, state.m2_filtered, state.output_filtered),
        state.covariance,
        state.fault_estimate,
        (state.last_output, state.last_m1, state.last_m2),
        output,
        coeffs,
        state.started,
        # Not expm1: 0.96-0.98x a whole rollout step at batch 4096 (float32 and float64).
        _one_minus_exp_over_fast,
    )
    return FilterState(
        m1f, m2f, yf, cov_next, fhat_next, m1, m2, output, jnp.ones_like(state.started)
    )


def _advance(filtered, cov, fhat, last, output, c: FilterCoefficients, go, one_minus_exp_over):
    """The recursion of :func:`update` on its five quantities: the filtered ``(M1, M2, y)``
    advanced by ``go`` (0 at the first sample, else 1: ``go * x`` with ``go = 1`` is exact) from
    the previous sample's ``last = (y, M1, M2)``, then ``P`` and ``fhat``; returns
    ``(m1f, m2f, yf, P_next, fhat_next)``."""
    m1f, m2f, yf = filtered
    last_output, last_m1, last_m2 = last
    m1f = m1f + go * ((c.decay - 1.0) * m1f + c.gain * last_m1)
    m2f = m2f + go * ((c.decay - 1.0) * m2f + c.gain * last_m2)
    yf = yf + go * (
        (c.decay - 1.0) * yf + c.gain * last_output + c.ramp_gain * (output - last_output)
    )
    n2 = 1.0 + m1f**2
    eps = (output - m1f * fhat - m2f - c.bandwidth * yf) / n2
    rate = cov * m1f**2 / n2
    fhat_next = fhat + c.sample_time * one_minus_exp_over(rate * c.sample_time) * (cov * eps * m1f)
    cov_next = cov * c.growth / (1.0 + (m1f**2 / n2) * cov * c.growth_integral)
    return m1f, m2f, yf, jnp.minimum(cov_next, c.max_covariance), fhat_next


def friction_estimate(state: FilterState) -> Array:
    """Friction force estimate ``F_hat = -fhat`` (N)."""
    return -state.fault_estimate


def run(
    params: FilterParams,
    output: Array,
    m1: Array,
    m2: Array,
    sample_time: float | Array,
    state: FilterState | None = None,
) -> tuple[Array, FilterState]:
    """Run the filter over a recorded stream, on its own.

    Args:
        params: filter gains.
        output, m1, m2: streams of ``y``, ``M1``, ``M2``, shape ``(n_samples,)``.
        sample_time: ``T``, s.
        state: initial state; default :func:`init`.

    Returns:
        ``(friction_estimates, final_state)``: the estimate in force *before* each sample's
        update (what a controller at that sample uses), shape ``(n_samples,)``; and the state
        after the last sample.
    """
    coeffs = discretize(params, jnp.asarray(sample_time, jnp.asarray(output).dtype))
    state = init(params) if state is None else state

    def step(s, inputs):
        y, a, b = inputs
        return update(s, y, a, b, coeffs), friction_estimate(s)

    final, estimates = jax.lax.scan(step, state, (output, m1, m2))
    return estimates, final


def run_batch(
    params: FilterParams,
    output: Array,
    m1: Array,
    m2: Array,
    sample_time: float | Array,
    state: FilterState | None = None,
) -> tuple[Array, FilterState]:
    """Run the filter over a batch of recorded streams at once: the fast path on CPU.

    The same filter as ``jax.vmap(run, in_axes=(None, 1, 1, 1, None), out_axes=(1, 0))``, to
    rounding (a few ulp per sample; float64 estimates agree to ~1e-15 relative), but laid out
    for XLA:CPU: the loop runs over time with the batch as the vector of each step (a row of a
    time-major array is contiguous), its state is the five filter quantities only (the last
    sample's inputs are read back from the arrays, the ``started`` flag is resolved by
    running the first sample on its own), and ``(1 - exp(-z)) / z`` avoids ``expm1``
    (:func:`_one_minus_exp_over_fast`). Typically 1.2-1.9x ``vmap(run)`` on one device
    (benchmarks/filter_throughput.py). Shard the batch axis over devices (``jax.sharding``,
    or ``shard_map``) to use several cores: the streams are independent, so no data moves
    between devices. On CPU the fastest setting is XLA's
    ``--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000000``
    (in ``XLA_FLAGS``, set before JAX starts): the whole loop then compiles to one kernel,
    with no per-step dispatch, which pays most at a few hundred to a few thousand streams per
    device. For streams of tens of MB, start the process with
    ``GLIBC_TUNABLES=glibc.malloc.hugetlb=1`` (glibc >= 2.35, transparent huge pages ``madvise``
    or ``always``): glibc maps every output above 32 MiB afresh, and with 4 KiB pages faulting
    it in can cost as much as the filter (2^24 filter-steps per call on a 2-core VM: 218 M/s
    with 4 KiB pages, 450 M/s with huge pages; ``benchmarks/filter_throughput.py``).

    Composes with ``jit``, ``vmap`` (over an extra leading axis) and ``grad``.

    Args:
        params: filter gains; scalars, or arrays of shape ``(batch,)`` (one per stream).
        output, m1, m2: streams of ``y``, ``M1``, ``M2``, time-major, shape
            ``(n_samples, batch)``.
        sample_time: ``T``, s.
        state: initial state, leaves of shape ``()`` or ``(batch,)``; default :func:`init`.

    Returns:
        ``(friction_estimates, final_state)``: the estimate before each sample's update,
        shape ``(n_samples, batch)``; the state after the last sample, leaves ``(batch,)``.
    """
    output, m1, m2 = jnp.asarray(output), jnp.asarray(m1), jnp.asarray(m2)
    if output.ndim != 2 or m1.shape != output.shape or m2.shape != output.shape:
        raise ValueError(
            "run_batch: output, m1 and m2 must share one shape (n_samples, batch); got "
            f"{output.shape}, {m1.shape}, {m2.shape}"
        )
    n, batch = output.shape
    dtype = output.dtype
    coeffs = discretize(params, jnp.asarray(sample_time, dtype))
    state = init(params) if state is None else state
    # Typed like a sample of the input (varying over the mesh axes it varies over, inside
    # shard_map): the loop's carry must enter with the type its body gives it. Exact: a select.
    lanes = jnp.ones((batch,), bool)
    state = jax.tree.map(lambda v: jnp.where(lanes, jnp.asarray(v, dtype), output[0]), state)
    if n == 0:
        state = jax.tree.map(lambda v: jnp.broadcast_to(jnp.asarray(v, dtype), (batch,)), state)
        return jnp.zeros((0, batch), dtype), state
    first = friction_estimate(state)
    after_first = update(state, output[0], m1[0], m2[0], coeffs)
    carry = tuple(after_first[:5])

    def body(k, loop):
        # update after the first sample (started = 1) on the lean state (m1f, m2f, yf, P, fhat),
        # the previous sample's inputs read back from the arrays, and (1 - exp(-z)) / z fast.
        carry, estimates = loop
        estimates = jax.lax.dynamic_update_index_in_dim(estimates, -carry[4], k, 0)
        y = jax.lax.dynamic_index_in_dim(output, k, 0, keepdims=False)
        last = [jax.lax.dynamic_index_in_dim(a, k - 1, 0, keepdims=False) for a in (output, m1, m2)]
        step = _advance(carry[:3], *carry[3:], last, y, coeffs, 1.0, _one_minus_exp_over_fast)
        return step, estimates

    estimates = jnp.zeros_like(output).at[0].set(first)
    carry, estimates = jax.lax.fori_loop(1, n, body, (carry, estimates))
    final = FilterState(*carry, m1[-1], m2[-1], output[-1], jnp.ones((batch,), dtype))
    return estimates, final
