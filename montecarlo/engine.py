"""The compiled part: one fixed-shape chunk of runs, sharded over every JAX device.

Run ``i`` uses ``key_i = fold_in(root_key, i)``; its scenario is drawn from
``fold_in(key_i, 0)`` (:func:`jaxftc.distribution.sample`) and its noise and disturbance from
``fold_in(key_i, 1)``, the same for every compensator compared (common random numbers). So a run's
results depend on ``(configuration, i)`` only: not on the chunk size, the number of devices or
processes, nor on an interruption.

A chunk is a vector of run indices of fixed length ``chunk_size`` (the last one is padded with
indices past ``N``, computed and dropped): one compilation serves every chunk. The index vector
is sharded over a 1-D mesh of all devices (``jax.sharding``); runs are independent, so the
partitioned program has no communication. Under ``jax.distributed`` the mesh spans every
process's devices, each process feeds and computes its own shard, and the results are gathered
with ``multihost_utils.process_allgather``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

import jaxftc
from jaxftc import estimators
from jaxftc.compensators import KINDS as COMPENSATORS
from jaxftc.compensators import selectors
from jaxftc.distribution import Distribution, sample
from jaxftc.rollout import rollout_estimate_error

METRICS = (
    "tracking_rmse",
    "friction_estimate_rmse",
    "model_friction_estimate_rmse",
    "max_abs_excursion",
    "control_effort",
    "max_abs_excursion_run",
    "compensator_estimate_rmse",
    "control_variation",
)
STATUSES = ("ok", "diverged", "nonfinite")
NOISE_STREAM = "counter"
"""The noise stream of every run (:mod:`jaxftc.noise`): the counter-based generator, the
cheapest per step. A run replays with ``jaxftc.rollout(loop.with_config(noise_stream=
"counter"), noise_key)`` (:func:`run_keys`)."""


class ChunkResult(NamedTuple):
    """Results of the runs of a chunk, as NumPy arrays (leading axis = run)."""

    index: np.ndarray  # (c,) int64
    draws: dict  # name -> (c,)
    metrics: dict  # name -> (c, k) over the compensators compared
    status: np.ndarray  # (c, k) int8 over the compensators compared, codes of STATUSES
    envelope: dict | None = None
    """The recorded runs among these (those with index < ``envelope_runs``): ``"index"``
    ``(m,)``, ``"time"`` ``(S,)``, and per envelope kind ``error.<kind>`` ``(m, S)`` (decimated
    estimate error) and ``ok.<kind>`` ``(m,)``; ``None`` when none is recorded."""


def run_keys(root_key, index):
    """``(sample_key, noise_key)`` of run ``index``."""
    key = jax.random.fold_in(root_key, index)
    return jax.random.fold_in(key, 0), jax.random.fold_in(key, 1)


def decimation(n_steps: int, samples: int) -> int:
    """Recording step of an envelope of about ``samples`` samples over ``n_steps``: the
    largest divisor of ``n_steps`` up to ``n_steps // samples`` (at least 1)."""
    top = max(n_steps // samples, 1)
    best = 1
    for i in range(1, math.isqrt(n_steps) + 1):  # divisors in pairs: O(sqrt(n)), not O(n)
        if n_steps % i == 0:
            best = max((best, *(d for d in (i, n_steps // i) if d <= top)))
    return best


def paired_runs(
    dist: Distribution,
    loop: jaxftc.ClosedLoop,
    root_key,
    indices,
    kinds=COMPENSATORS,
    every: int | None = None,
):
    """Draw the scenarios of runs ``indices`` and run every compensator of ``kinds`` on each,
    with the run's noise (``loop`` must run the rival estimators among them:
    :meth:`jaxftc.ClosedLoop.with_estimators`).

    The compensators are the outer batch axis and the runs the inner one, so that every array
    of a rollout step is laid out ``(compensator, run)``, contiguous over the runs: XLA:CPU's
    kernels then vectorise over the runs; and the envelope's samples are kept in the scan's
    carry (:func:`jaxftc.rollout.rollout_estimate_error`). Together: a step costs about 0.89x
    what it did run-major with ``rollout(every=...)``'s nested scan; a run's results are the
    same up to float rounding.

    Args:
        indices: ``(c,)`` run indices.
        every: also record the applied estimate's error every ``every`` samples (static).

    Returns:
        ``(draws, metrics, record)``: draws ``(c,)``; each metric ``(c, k)`` over ``kinds``;
        ``record`` is ``()``, or with ``every`` ``(time (c, k, S), error (c, k, S))``.
    """

    def prepare(index):
        k_sample, k_noise = run_keys(root_key, index)
        sampled, draws = sample(dist, loop, k_sample)
        return sampled, draws, k_noise

    sampled, draws, k_noise = jax.vmap(prepare)(indices)
    hots = selectors(kinds, loop.params.sample_time.dtype)

    def one(hot, run, key):
        run = run.replace(compensator=hot)
        if every is None:
            return jaxftc.rollout_metrics(run, key), ()
        record, m = rollout_estimate_error(run, key, every)
        return m, record

    per_kind = jax.vmap(one, in_axes=(None, 0, 0))  # over the runs
    metrics, record = jax.vmap(per_kind, in_axes=(0, None, None))(hots, sampled, k_noise)
    return draws, *jax.tree.map(lambda a: jnp.swapaxes(a, 0, 1), (metrics, record))


def status_codes(metrics) -> jax.Array:
    """Codes of :data:`STATUSES`: ok, diverged, non-finite (which takes precedence)."""
    code = {s: i for i, s in enumerate(STATUSES)}
    return jnp.where(
        metrics.nonfinite,
        code["nonfinite"],
        jnp.where(metrics.diverged, code["diverged"], code["ok"]),
    ).astype(jnp.int8)


class Engine:
    """A compiled, sharded chunk function for one configuration.

    Args:
        loop: the built scenario (``jaxftc.build``).
        dist: the scenario distribution.
        seed: root seed (``root_key = jax.random.key(seed)``).
        chunk_size: requested runs per chunk; rounded up to a multiple of the device count.
        devices: default ``jax.devices()`` (all processes' devices under ``jax.distributed``).
        compensators: the kinds compared on every run (default the paper's four).
        envelope_runs: runs ``0 .. envelope_runs - 1`` also return the error of the estimate
            each of :func:`envelope_kinds` applies, decimated to about ``envelope_samples``
            samples (:attr:`ChunkResult.envelope`): the envelope is recorded in the same pass
            as the metrics, by the same compiled program (every run of a chunk records; the
            chunks past the recorded runs drop it). 0: nothing recorded.
        envelope_samples: see ``envelope_runs``.
        noise_stream: the loops' :attr:`jaxftc.rollout.LoopConfig.noise_stream` (default
            :data:`NOISE_STREAM`).
    """

    def __init__(
        self,
        loop,
        dist: Distribution,
        seed: int,
        chunk_size: int,
        devices=None,
        compensators=COMPENSATORS,
        envelope_runs: int = 0,
        envelope_samples: int = 200,
        noise_stream: str = NOISE_STREAM,
    ):
        self.devices = list(jax.devices() if devices is None else devices)
        n_dev = len(self.devices)
        self.chunk_size = -(-chunk_size // n_dev) * n_dev
        self.mesh = Mesh(np.array(self.devices), ("runs",))
        self.sharded = NamedSharding(self.mesh, PartitionSpec("runs"))
        self.replicated = NamedSharding(self.mesh, PartitionSpec())
        self.compensators = tuple(compensators)
        self.loop = loop.with_estimators(self.compensators).with_config(noise_stream=noise_stream)
        self.dist = dist
        self.seed = seed
        self._compiled = self._lowered = None
        kinds = envelope_kinds(self.compensators)
        self.envelope_kinds = kinds if envelope_runs > 0 else ()
        self.envelope_runs = envelope_runs if self.envelope_kinds else 0
        self.envelope_every = decimation(loop.config.n_steps, envelope_samples)
        every = self.envelope_every if self.envelope_runs else None
        columns = self._columns = [self.compensators.index(k) for k in self.envelope_kinds]

        def chunk(root_key, indices):
            draws, metrics, record = paired_runs(
                dist, self.loop, root_key, indices, self.compensators, every
            )
            out = {name: getattr(metrics, name) for name in METRICS}
            status = status_codes(metrics)
            if every is None:
                return draws, out, status, ()
            time, error = record
            return draws, out, status, (time[:, 0], error[:, columns])

        self._fn = jax.jit(
            chunk, in_shardings=(self.replicated, self.sharded), out_shardings=self.sharded
        )

    def _inputs(self, start: int):
        indices = np.arange(start, start + self.chunk_size, dtype=np.uint32)
        if jax.process_count() == 1:
            idx = jax.device_put(indices, self.sharded)
        else:
            idx = jax.make_array_from_callback(indices.shape, self.sharded, lambda s: indices[s])
        return jax.random.key(self.seed), idx

    def lower(self) -> None:
        """Trace and lower the chunk function (once), not compiling it yet: a process that
        will load the compiled program from the persistent compilation cache once another
        process has written it does this meanwhile."""
        if self._compiled is None and self._lowered is None:
            self._lowered = self._fn.lower(*self._inputs(0))

    def compile(self) -> None:
        """Compile the chunk function (once; every chunk has the same shape)."""
        if self._compiled is None:
            self.lower()
            self._compiled, self._lowered = self._lowered.compile(), None

    def run_chunk(self, start: int, stop: int) -> ChunkResult:
        """Runs ``start .. stop - 1`` (``stop - start <= chunk_size``), gathered to NumPy."""
        self.compile()
        key, idx = self._inputs(start)
        draws, metrics, status, record = self._compiled(key, idx)
        recorded = max(min(stop, self.envelope_runs) - start, 0)
        if not recorded:
            record = ()  # computed, not gathered
        draws, metrics, status, record = _to_host((draws, metrics, status, record))
        keep = stop - start
        env = None
        if recorded:
            time, error = record
            ok = status[:recorded] == STATUSES.index("ok")
            env = {"index": np.arange(start, start + recorded, dtype=np.int64), "time": time[0]}
            for j, (kind, col) in enumerate(zip(self.envelope_kinds, self._columns, strict=True)):
                env[f"error.{kind}"] = error[:recorded, j]
                env[f"ok.{kind}"] = ok[:, col]
        return ChunkResult(
            np.arange(start, stop, dtype=np.int64),
            {k: v[:keep] for k, v in draws.items()},
            {k: v[:keep] for k, v in metrics.items()},
            status[:keep],
            env,
        )


def _to_host(tree):
    if jax.process_count() == 1:
        return jax.tree.map(np.asarray, tree)
    from jax.experimental import multihost_utils

    return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))


ENVELOPE_KINDS = ("nlga", "model")
"""The compensators whose applied estimate :func:`envelope` records by default."""


def envelope_kinds(compensators) -> tuple[str, ...]:
    """The kinds of ``compensators`` that apply an estimate (all but ``none`` and ``oracle``)."""
    return tuple(k for k in compensators if k in estimators.buildable())


def envelope(
    loop,
    dist: Distribution,
    seed: int,
    runs: int,
    samples: int,
    kinds=ENVELOPE_KINDS,
    noise_stream: str = NOISE_STREAM,
):
    """Friction-estimate error over time for the first ``runs`` runs (decimated recording), in
    a program of its own: what :class:`Engine` records in its chunks (``envelope_runs``),
    computed apart (a check of it).

    Returns:
        ``(time (k,), error, ok)``: ``error[kind]`` ``(runs, k)`` is the error of the estimate
        each compensator of ``kinds`` applies (the NLGA filter's under ``nlga``, the
        model-based estimate under ``model``, ...), in the plant's force unit; ``ok[kind]``
        ``(runs,)`` flags its runs that did not fail.
    """
    kinds = tuple(kinds)
    n = loop.config.n_steps
    every = decimation(n, samples)
    loop = loop.with_estimators(kinds).with_config(noise_stream=noise_stream)
    hots = selectors(kinds, loop.params.sample_time.dtype)

    def one(index):
        k_sample, k_noise = run_keys(jax.random.key(seed), index)
        sampled, _ = sample(dist, loop, k_sample)

        def rec(hot):
            traj, m = jaxftc.rollout(sampled.replace(compensator=hot), k_noise, every=every)
            return traj, ~(m.diverged | m.nonfinite)

        return jax.vmap(rec)(hots)

    traj, ok = jax.jit(jax.vmap(one))(jnp.arange(runs, dtype=jnp.uint32))
    error, good = {}, {}
    for j, kind in enumerate(kinds):
        error[kind] = np.asarray(traj.estimate[:, j] - traj.friction[:, j])
        good[kind] = np.asarray(ok[:, j])
    return np.asarray(traj.time[0, 0]), error, good
