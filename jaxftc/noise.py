"""Per-sample Gaussian draws for the closed loop: the ``per_step`` stream (bit-identical to
``jax.random``) and the cheaper ``counter`` stream.

``per_step`` stream
-------------------
The rollout's default noise stream draws sample ``k``'s values as::

    jax.random.normal(jax.random.fold_in(key, k), (n,), jnp.float32)

:func:`step_normals` returns exactly those ``n`` numbers (bit for bit; ``tests/test_noise.py``
checks it against ``jax.random`` itself), computed in a form XLA:CPU compiles far better inside
a ``lax.scan`` under ``vmap``:

- JAX lowers its Threefry-2x32 primitive on CPU with its 5 groups of rounds as a rolled
  ``fori_loop`` (to keep compile times short). Inside the rollout's scan that is a loop inside
  the loop body, run once per sample, with the rotation amounts as loop-carried values. Here the
  hash is the same Threefry written out unrolled (the form JAX emits for GPU and TPU), traced
  as plain ``lax`` ops that fuse with the rest of the step.
- ``jax.random.bits(key, (n,))`` hashes an ``(n,)`` counter; under ``vmap`` that is a
  ``(batch, n)`` array whose per-run key is broadcast along the minor axis, which XLA:CPU
  vectorises poorly. Here each of the ``n`` words is hashed on its own ``(batch,)`` array.

On a 2-core Xeon at batch 4096 the draw of five normals per sample inside a scan falls from
60-130 ns to about 20 ns per run-step (``python benchmarks/closed_loop_throughput.py``
profiles it). The rollout also carries each draw from one step to the next
(:mod:`jaxftc.rollout`), so that XLA computes it once per step.

Where the fast path cannot promise the same numbers (a non-Threefry key, or the
non-partitionable Threefry mode), :func:`step_normals` uses ``jax.random`` directly, so the
numbers never depend on which path ran.

``counter`` stream
------------------
A counter-based generator built from Chris Wellons' ``lowbias32`` 32-bit integer mixer
(hash-prospector; ``x ^= x >> 16; x *= 0x7feb352d; x ^= x >> 15; x *= 0x846ca68b;
x ^= x >> 16``, a bijection of uint32), in uint32 arithmetic only (no uint64 in JAX's float32
mode). Value ``j`` (``0 <= j < n``) of sample ``k`` of a run is, with ``+`` and ``*`` modulo
``2**32``:

1. Once per run (:func:`counter_key`): the key's uint32 words ``jax.random.key_data(key)``,
   ``(k0, k1)`` for Threefry (another implementation's words ``w_0 .. w_m``: ``k1 = w_m``, and
   ``k0`` is ``w_0`` folded with ``w_1 .. w_{m-1}`` by ``k0 = triple32(k0) ^ w_i``), become two
   run constants,
   ``s0 = triple32(triple32(k0 ^ C0) ^ k1)`` and ``s1 = triple32(triple32(k1 ^ C1) ^ s0)``
   (``triple32`` is Wellons' 3-round mixer, bias 0.02; ``C0 = 0x243f6a88``,
   ``C1 = 0x85a308d3``, the digits of pi). Neighbouring seeds and split keys thus give
   unrelated ``(s0, s1)``; this costs nothing per step.
2. Per value: the counter ``c = k n + j``, the 32-bit hash
   ``h = lowbias32(lowbias32(c ^ s0) + s1)``: two keyed rounds, so that two runs' streams
   cannot be shifted copies of each other (one round keyed by ``s0`` alone would make runs
   whose ``s0`` differ in low bits permutations of one another).
3. Uniform: the 23 high bits ``m = h >> 9`` give ``p = (2 m + 1) 2**-24``, the midpoints of
   ``2**23`` equal cells of ``(0, 1)`` (never 0 or 1; symmetric about 1/2), held exactly in
   float32 as ``q = p - 1/2 = (2 m + 1 - 2**23) 2**-24``.
4. Normal: ``z = Phi^-1(p)`` by Wichura's algorithm AS 241 ``PPND7`` (Appl. Statist. 37,
   477-484, 1988; the 7-digit version): ``|q| <= 0.425``: ``z = q A(r) / B(r)``,
   ``r = 0.180625 - q**2``; else ``s = sqrt(-log(1/2 - |q|)) - 1.6``,
   ``z = sign(q) C(s) / D(s)`` (``A, B, C`` cubics, ``D`` a quadratic). Its third region
   (``s > 5``, ``p < 1e-11``) is never reached here and is left out. In float32 it is within
   1.3e-6 of ``scipy.special.ndtri`` on all 2**23 values of ``p``, increasing and odd in ``q``;
   ``|z| <= Phi^-1(1 - 2**-24) = 5.2947`` (the tails beyond, ``P(|Z| > 5.29) = 1.2e-7``, are
   cut). It costs about 0.6x ``sqrt(2) lax.erf_inv(2 q)`` (which XLA evaluates with a
   ``log1p``, two degree-8 polynomials and nine selects, and which is 17x less accurate in the
   tails: 2.2e-5). The inverse CDF, not the hash, is most of the draw's cost.

Limits: for a fixed run the map ``c -> h`` is a bijection, so the stream has period ``2**32``
values: samples ``k < 2**32 / n`` (858 993 459 samples for the cart-pole's ``n = 5``, i.e.
about 10 days of 1 kHz sampling); past that the counter wraps and values repeat. The values
depend on the key, ``k``, ``j`` (and ``n``) only: not on the batch, the horizon or chunking.
The hash and the uniform are integer arithmetic, the same on every device; the normal is
float32 ``log``, ``sqrt`` and polynomials, the same bits in every XLA:CPU program (see
:func:`normal_quantile`), but another backend's ``log`` may round it differently.
It is not a cryptographic generator and is not ``jax.random``'s numbers: it is a different
realisation of white Gaussian noise (``tests/test_noise_counter.py`` checks its moments,
tails, KS/Anderson-Darling fit and serial, cross-word and cross-seed correlation). Per value it
is 12 integer ops where Threefry-2x32 is 20 add-rotate-xor rounds (plus one more hash per
sample for ``fold_in``), then one ``log``, ``sqrt`` and division.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array, lax

_ROTATIONS = (13, 15, 26, 6, 17, 29, 16, 24)
"""Threefry-2x32's rotation amounts, bits, of rounds ``0 .. 7`` (mod 8) (Salmon et al., 2011)."""
_PARITY = np.uint32(0x1BD11BDA)
"""The key schedule's parity constant (Threefish's ``C240`` for 32-bit words)."""


def fast_path_available(key: Array) -> bool:
    """Whether :func:`step_normals` can use the unrolled, per-word hash for ``key``."""
    return (
        bool(jax.config.jax_threefry_partitionable)
        and jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)
        and str(jax.random.key_impl(key)) == "threefry2x32"
    )


def _rotate_left(x: Array, bits: int) -> Array:
    return lax.shift_left(x, np.uint32(bits)) | lax.shift_right_logical(x, np.uint32(32 - bits))


def threefry2x32(k1: Array, k2: Array, x1: Array, x2: Array) -> tuple[Array, Array]:
    """The Threefry-2x32 hash (20 rounds) of counter ``(x1, x2)`` under key ``(k1, k2)``.

    Same values as ``jax.extend.random.threefry2x32_p`` (Salmon, Moraes, Dror and Shaw,
    "Parallel random numbers: as easy as 1, 2, 3", SC 2011): five groups of four
    add-rotate-xor rounds, each group followed by a key injection; written out unrolled, with
    constant rotations, so that it compiles to plain ``lax`` ops (JAX's own CPU lowering of the
    primitive is a rolled loop). All arguments are uint32 arrays (broadcast together).
    """
    keys = (k1, k2, k1 ^ k2 ^ _PARITY)
    x1 = x1 + keys[0]
    x2 = x2 + keys[1]
    for group in range(1, 6):
        first = 4 * ((group - 1) % 2)
        for bits in _ROTATIONS[first : first + 4]:
            x1 = x1 + x2
            x2 = _rotate_left(x2, bits)
            x2 = x1 ^ x2
        x1 = x1 + keys[group % 3]
        x2 = x2 + keys[(group + 1) % 3] + np.uint32(group)
    return x1, x2


def _normal_from_bits(bits: Array) -> Array:
    # jax.random.normal for float32: a uniform on [nextafter(-1, 0), 1) from the 23 high bits,
    # then sqrt(2) erfinv(u) (jax/_src/random: _uniform, _normal_real).
    f32 = np.float32
    mantissa = lax.shift_right_logical(bits, np.uint32(32 - 23)) | np.array(1.0, f32).view(
        np.uint32
    )
    floats = lax.bitcast_convert_type(mantissa, jnp.float32) - f32(1.0)
    lo = np.nextafter(f32(-1.0), f32(0.0), dtype=f32)
    hi = f32(1.0)
    u = lax.max(lo, floats * (hi - lo) + lo)
    return f32(np.sqrt(2)) * lax.erf_inv(u)


def sample_key(key: Array, k: Array):
    """Sample ``k``'s key, ``fold_in(key, k)``: on the fast path its two uint32 words (a tuple),
    else the typed key. Pass it to :func:`sample_normals`."""
    if not fast_path_available(key):
        return jax.random.fold_in(key, k)
    data = jax.random.key_data(key)
    # fold_in(key, k) = threefry(key, (0, k)) for a uint32 k (threefry_seed pads with zeros).
    return threefry2x32(data[0], data[1], jnp.zeros((), jnp.uint32), jnp.asarray(k, jnp.uint32))


def sample_normals(sample: Array | tuple, n: int) -> tuple[Array, ...]:
    """The ``n`` float32 standard normals ``jax.random.normal(sample, (n,))`` of a
    :func:`sample_key`, as a tuple of scalars."""
    if not isinstance(sample, tuple):
        draw = jax.random.normal(sample, (n,), jnp.float32)
        return tuple(draw[i] for i in range(n))
    k1, k2 = sample
    zero = jnp.zeros((), jnp.uint32)
    out = []
    for i in range(n):
        # Word i of the partitionable bits: the xor of the two halves of threefry(key, (0, i)).
        b1, b2 = threefry2x32(k1, k2, zero, jnp.full((), i, jnp.uint32))
        out.append(_normal_from_bits(b1 ^ b2))
    return tuple(out)


def step_normals(key: Array, k: Array, n: int) -> tuple[Array, ...]:
    """The ``n`` float32 standard normals ``jax.random.normal(fold_in(key, k), (n,))``.

    Args:
        key: a typed PRNG key (``jax.random.key``), scalar.
        k: the sample index, uint32 scalar.
        n: how many values (static).

    Returns:
        A tuple of ``n`` float32 scalars, bit-identical to the ``jax.random`` expression.
    """
    return sample_normals(sample_key(key, k), n)


def _lowbias32(x: Array) -> Array:
    # Wellons, hash-prospector: 2-round multiply-xorshift, bias 0.17 (a uint32 bijection).
    x = x ^ lax.shift_right_logical(x, np.uint32(16))
    x = x * np.uint32(0x7FEB352D)
    x = x ^ lax.shift_right_logical(x, np.uint32(15))
    x = x * np.uint32(0x846CA68B)
    return x ^ lax.shift_right_logical(x, np.uint32(16))


def _triple32(x: Array) -> Array:
    # Wellons, hash-prospector: 3-round multiply-xorshift, bias 0.021 (a uint32 bijection).
    x = x ^ lax.shift_right_logical(x, np.uint32(17))
    x = x * np.uint32(0xED5AD4BB)
    x = x ^ lax.shift_right_logical(x, np.uint32(11))
    x = x * np.uint32(0xAC4C1B51)
    x = x ^ lax.shift_right_logical(x, np.uint32(15))
    x = x * np.uint32(0x31848BAB)
    return x ^ lax.shift_right_logical(x, np.uint32(14))


def counter_key(key: Array) -> tuple[Array, Array]:
    """The ``counter`` stream's two uint32 run constants ``(s0, s1)`` of a typed PRNG key
    (module docstring, step 1). Compute once per run, outside the loop."""
    words = jnp.ravel(jax.random.key_data(key)).astype(jnp.uint32)
    a = words[0]
    for i in range(1, words.shape[0] - 1):
        a = _triple32(a) ^ words[i]
    last = words[-1] if words.shape[0] > 1 else jnp.zeros((), jnp.uint32)
    s0 = _triple32(_triple32(a ^ np.uint32(0x243F6A88)) ^ last)
    s1 = _triple32(_triple32(last ^ np.uint32(0x85A308D3)) ^ s0)
    return s0, s1


def counter_bits(run: tuple[Array, Array], counter: Array) -> Array:
    """The 32-bit hash ``lowbias32(lowbias32(counter ^ s0) + s1)`` of a uint32 ``counter``
    under the run constants ``run = counter_key(key)`` (broadcast together)."""
    s0, s1 = run
    return _lowbias32(_lowbias32(jnp.asarray(counter, jnp.uint32) ^ s0) + s1)


def counter_uniform(bits: Array) -> Array:
    """float32 ``q = p - 1/2 = (2 (bits >> 9) + 1 - 2**23) 2**-24`` (exact): ``p`` is the
    midpoint grid of ``(0, 1)`` (module docstring, step 3)."""
    m = lax.shift_right_logical(bits, np.uint32(9)).astype(jnp.int32)
    return (2 * m + (1 - 2**23)).astype(jnp.float32) * np.float32(2.0**-24)


# Wichura (1988), AS 241 PPND7: numerators and denominators, highest power first.
_PPND7_A = (59.109374720, 159.29113202, 50.434271938, 3.3871327179)
_PPND7_B = (67.187563600, 78.757757664, 17.895169469, 1.0)
_PPND7_C = (0.17023821103, 1.3067284816, 2.7568153900, 1.4234372777)
_PPND7_D = (0.12021132975, 0.73700164250, 1.0)


def _horner(coefficients, x: Array) -> Array:
    acc = jnp.full_like(x, np.float32(coefficients[0]))
    for c in coefficients[1:]:
        acc = acc * x + np.float32(c)
    return acc


@jax.jit
def normal_quantile(q: Array) -> Array:
    """``Phi^-1(1/2 + q)`` for float32 ``q`` in ``(-1/2, 1/2)`` with ``1/2 - |q| >= 1e-11``:
    AS 241 ``PPND7`` (module docstring, step 4), one division for both regions.

    XLA:CPU contracts ``a * b + c`` into one fused multiply-add inside a kernel, so the same
    polynomial rounds differently where a program splits it over kernels (op by op, eagerly; or
    fused with the hash at batch 1 but not at batch 64: 1-2 ulp apart in 10-40 % of values).
    As one jitted function behind optimisation barriers it is one kernel in every program
    measured (eager, jit, vmap, scan, rollouts of any batch and horizon;
    ``tests/test_noise_counter.py``), bit for bit."""
    f32 = np.float32
    q = lax.optimization_barrier(q)
    r = f32(0.180625) - q * q
    s = jnp.sqrt(-jnp.log(f32(0.5) - jnp.abs(q))) - f32(1.6)
    central = jnp.abs(q) <= f32(0.425)
    num = jnp.where(central, q * _horner(_PPND7_A, r), jnp.sign(q) * _horner(_PPND7_C, s))
    den = jnp.where(central, _horner(_PPND7_B, r), _horner(_PPND7_D, s))
    return lax.optimization_barrier(num / den)


def counter_normals(run: tuple[Array, Array], k: Array, n: int) -> tuple[Array, ...]:
    """Sample ``k``'s ``n`` float32 standard normals of the ``counter`` stream.

    Args:
        run: ``counter_key(key)``, two uint32 scalars (or arrays: one run each).
        k: the sample index, uint32 scalar, ``k < 2**32 / n``.
        n: how many values (static).

    Returns:
        A tuple of ``n`` float32 arrays shaped like ``run``'s words:
        ``normal_quantile(counter_uniform(counter_bits(run, k n + j)))``, ``j = 0 .. n - 1``.
    """
    base = jnp.asarray(k, jnp.uint32) * np.uint32(n)
    return tuple(
        normal_quantile(counter_uniform(counter_bits(run, base + np.uint32(j)))) for j in range(n)
    )
