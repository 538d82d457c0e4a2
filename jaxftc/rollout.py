"""The closed loop of paper Fig. 2 as one pure function: plant + friction + estimators + state
feedback + compensator, sampled-data, rolled out with ``lax.scan``, for any
:class:`~jaxftc.plants.Plant`.

:func:`build` turns a validated :class:`~jaxftc.scenario.Scenario` into a :class:`ClosedLoop`
pytree: its leaves are every float of the scenario (plant and nominal parameters, friction,
estimator gains, feedback gain, noise levels, ...; the scenario keys and the leaves they set
are :mod:`jaxftc.names`) and its static part is what changes shapes or code paths (the plant,
model choices, number of steps, substeps). :func:`rollout` ``(loop, key)`` is pure: it
compiles once per static part, ``vmap``s over keys and over any leaf, and is differentiable
with respect to every leaf (use ``friction.smoothing > 0`` for gradients through the
friction).

The pieces: :func:`init` and :func:`step` (one sample, public: a user's own loop), the noise
strategies (:mod:`jaxftc.streams`), and the recorders around the step in the scan (the
trajectory, the metrics' running sums, the kept estimate errors of the Monte Carlo's
envelope).

Timing, per sample ``k`` (``t_k = k T``): measure ``x_k + noise``; ``u_k = sat(-K (x_meas -
x_ref) + F_comp)`` with the selected estimator's estimate from the samples before ``k``
(``sat`` clips to ``controller.max_input``); update the estimators with ``(y_k, M1_k,
M2(x_meas, u_k))``; integrate the plant over ``[t_k, t_k + T]`` by RK4 with ``u_k`` and the
disturbance ``d_k`` held.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import partial, reduce
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from . import adaptive_filter as af
from . import compensators, estimators, friction, lqr, names, nlga, reference, streams
from .estimators import Sample
from .estimators import scenario_gains as estimator_gains
from .estimators.model import ModelCompensatorParams
from .metrics import Metrics, accumulate, accumulator, finalize
from .plants import Plant
from .scenario import Scenario, ScenarioError


class LoopParams(NamedTuple):
    """Every float of a closed-loop scenario (the leaves of :class:`ClosedLoop`)."""

    plant: tuple  # the simulated plant's Plant.Params
    nominal: tuple  # the model used by the filter (and the LQR design), Plant.Params
    friction: friction.FrictionParams
    friction_offset: Array  # constant offset force added to the plant's friction, N
    filter: af.FilterParams
    estimators: dict  # rival estimator name -> its Params (every shipped one; jaxftc.estimators)
    gain: Array  # state feedback K, (n,)
    state_weight: Array  # LQR Q diagonal, (n,) (ClosedLoop.redesign)
    input_weight: Array  # LQR R (ClosedLoop.redesign)
    max_input: Array  # saturation of the applied u (LoopConfig.saturated)
    model_compensator: ModelCompensatorParams
    compensator: Array  # one-hot over compensators.KINDS
    switch_on: Array  # s
    reference: reference.ReferenceParams
    noise_std: Array  # (n,)
    disturbance_std: Array
    initial_state: Array  # (n,)
    sample_time: Array  # s
    window_start: Array  # s
    window_stop: Array  # s
    state_limit: Array  # (n,) |x_j| past which the run is diverged (LoopConfig.limited_states)
    recorded: reference.RecordedSignals | None = None  # a record's samples the loop follows


@dataclass(frozen=True)
class LoopConfig:
    """Static part of a closed loop: selects code paths and shapes."""

    plant: Plant
    friction_model: str
    reference: str
    n_steps: int
    substeps: int
    feedforward: bool = False
    lqr: bool = True
    """Whether the gain is the LQR design of the nominal model (else ``controller.gain``)."""
    saturated: bool = False
    """Whether ``u`` is clipped to ``max_input`` (a finite ``controller.max_input`` at build)."""
    friction_offset: bool = False
    """Whether the constant friction offset (and the model compensator's) is added: a non-zero
    ``friction.offset`` or ``compensator.model_offset`` at build, or a distribution that draws
    the offset. Otherwise those two leaves are not read (they cost about 7 % per step)."""
    smooth_friction: bool | None = False
    """Whether ``sign(v)`` in the plant's friction and the model compensator is
    ``tanh(v / friction.smoothing)``: ``friction.smoothing > 0`` at build. Static, so that the
    exact friction (smoothing 0, the default) computes no ``tanh`` per stage (about 5 % of a
    step); on a loop built with smoothing 0 the ``smoothing`` leaves are not read, and one
    built with smoothing > 0 needs it to stay > 0. ``None`` decides by the leaves' values
    (both computed, one selected: the same numbers), for a loop whose smoothing changes after
    build (``loop.with_config(smooth_friction=None)``)."""
    limited_states: tuple[int, ...] = ()
    """The states checked against ``state_limit`` (its finite entries at build; the limits
    themselves are leaves). Fixed at build so that unchecked states cost nothing per step."""
    estimators: tuple = ()
    """The estimators with ``runs = "selected"`` (:mod:`jaxftc.estimators`: the rival channel
    estimators and a user's) this program runs beside those that always run (the NLGA filter
    and the model-based compensator, whose estimates the metrics report, and the oracle).
    Static: a scenario compiles in only the one its ``compensator.kind`` selects, so the
    NLGA-only loop costs what it did."""
    recorded_input: bool = False
    """Whether ``u`` is the record's input (``controller.input = "recorded"``: an open-loop
    record replayed) instead of the feedback and the compensator."""
    noise_stream: str = "per_step"
    """How the key becomes noise: ``"per_step"`` (default) draws sample ``k``'s ``n + 1`` values
    from ``fold_in(key, k)`` inside the loop (no horizon-sized arrays, so the forward memory of
    :func:`rollout_metrics` does not grow with the horizon; faster on CPU, see
    :mod:`jaxftc.noise`; and the noise at sample ``k`` does not depend on the horizon);
    ``"counter"`` draws the same ``n + 1`` values per sample from a cheap counter-based hash
    of ``(key, k, j)`` instead (:mod:`jaxftc.noise`, "counter stream": two multiply-xorshift
    mixers per value instead of six Threefry hashes per sample, and Wichura's inverse normal
    CDF instead of ``erf_inv``; per step, horizon-independent, reproducible, for samples
    ``k < 2**32 / (n + 1)``; about 0.8x the step time of ``"per_step"`` on CPU at batch 4096);
    ``"block"`` draws the whole
    ``(n_steps, n)`` noise and ``(n_steps,)`` disturbance arrays up front. All are white Gaussian
    with the configured std, drawn in float32 for every dtype; they are different realisations.
    """

    def __post_init__(self):
        if self.noise_stream not in NOISE_STREAMS:
            raise ValueError(
                f"noise_stream {self.noise_stream!r} is not one of {', '.join(NOISE_STREAMS)}"
            )


NOISE_STREAMS = ("block", "per_step", "counter")


@partial(jax.tree_util.register_dataclass, data_fields=["params"], meta_fields=["config"])
@dataclass(frozen=True)
class ClosedLoop:
    """A built scenario: ``config`` (static) and ``params`` (pytree leaves)."""

    config: LoopConfig
    params: LoopParams

    def with_compensator(self, kind: str) -> ClosedLoop:
        """Copy with another compensator. The selector is a leaf, so the paper's four kinds
        and the rival estimators already in ``config.estimators`` share the compiled code; a
        rival not yet there is added (a new static part: one more compile)."""
        loop = self.with_estimators((kind,)) if kind in compensators.RIVALS else self
        return loop.replace(compensator=compensators.one_hot(kind, self.params.sample_time.dtype))

    def with_estimators(self, kinds) -> ClosedLoop:
        """Copy that also runs the rival estimators ``kinds`` (names; others are ignored), so
        that a batch over selectors of those kinds (``vmap``) is one program."""
        have = self.config.estimators
        new = [estimators.get(k) for k in kinds if k in compensators.RIVALS]
        extra = tuple(e for e in dict.fromkeys(new) if e not in have)
        return self.with_config(estimators=have + extra) if extra else self

    def replace(self, **changes) -> ClosedLoop:
        """Copy with some :class:`LoopParams` fields replaced (works on traced values)."""
        return ClosedLoop(self.config, self.params._replace(**changes))

    def with_config(self, **changes) -> ClosedLoop:
        return ClosedLoop(dataclasses.replace(self.config, **changes), self.params)

    def redesign(self) -> ClosedLoop:
        """Copy with the LQR gain recomputed from the loop's own nominal model,
        ``state_weight`` and ``input_weight`` leaves, inside JAX (:func:`jaxftc.lqr.design`):
        differentiable, ``vmap``-able, usable under ``jit``. :func:`build` computes the same
        gain once with ``control.lqr``; call this after changing those leaves. A loop with an
        explicit ``controller.gain`` is returned unchanged."""
        if not self.config.lqr:
            return self
        p = self.params
        k = lqr.design(self.config.plant, p.nominal, p.state_weight, p.input_weight)
        return self.replace(gain=k.astype(p.gain.dtype))


class Trajectory(NamedTuple):
    """Sampled trajectory, leading axis = sample ``k`` (``n_steps``)."""

    time: Array  # (k,) s
    state: Array  # (k, n) true state at t_k
    measured_state: Array  # (k, n)
    output: Array  # (k,) tracked output at t_k
    reference: Array  # (k,) its reference
    control: Array  # (k,) applied u, N
    friction: Array  # (k,) true friction force at t_k, N
    friction_estimate: Array  # (k,) NLGA estimate F_hat used at t_k, N
    model_friction_estimate: Array  # (k,) model-based estimate at t_k, N
    compensation: Array  # (k,) force actually added to the feedback, N
    disturbance: Array  # (k,) disturbance over [t_k, t_k+T)
    covariance: Array  # (k,) filter P at t_k
    excursion: Array  # (k,) the plant's excursion (cart-pole: pole angle)
    estimate: Array  # (k,) the selected compensator's friction estimate, also before switch-on


def decoupled_output(plant: Plant) -> nlga.DecoupledOutput:
    """The NLGA design of ``plant``'s decoupled output (unchecked; :func:`build` checks it)."""
    return nlga.plant_output(plant)


def build(scenario: Scenario, dtype=None) -> ClosedLoop:
    """Resolve a scenario into a :class:`ClosedLoop`.

    Uses ``controller.gain`` when set, else computes the LQR gain with ``control.lqr`` on the
    ``jax.jacfwd`` linearisation of the nominal model; checks the NLGA design (decoupling,
    detectability) on the nominal model.

    Args:
        scenario: validated scenario.
        dtype: ``jnp.float32``/``jnp.float64``; default ``scenario.simulation.dtype``.
            float64 needs ``jax.config.update("jax_enable_x64", True)`` first.

    Raises:
        ScenarioError: float64 without x64.
        DesignError: the plant's output is not decoupled or the friction is not visible in it,
            or the compensator is an estimator whose needs the channel does not meet.
    """
    dtype = jnp.dtype(dtype or scenario.simulation.dtype)
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        raise ScenarioError(
            "simulation.dtype = 'float64': needs jax_enable_x64 "
            "(jax.config.update('jax_enable_x64', True)) or dtype float32"
        )
    s = scenario
    model = s.plant_model

    def a(v):
        return jnp.asarray(np.asarray(v, np.float64), dtype)

    parameter_names = model.parameter_names
    nominal64 = tuple(float(getattr(s.nominal, k)) for k in parameter_names)
    if s.controller.gain is None:
        try:
            lqr.check(model, nominal64, s.controller.state_weight, s.controller.input_weight)
        except ValueError as e:
            raise ScenarioError(f"LQR design: {e}") from None
        k, _ = lqr.gain(model, nominal64, s.controller.state_weight, s.controller.input_weight)
    else:
        k = np.asarray(s.controller.gain, np.float64)
    nominal = model.params(s.nominal, dtype)
    nlga.plant_design(model, nominal)
    if s.compensator.kind in compensators.RIVALS:
        estimators.check_channel(s.compensator.kind, model, nominal)
    gains = estimator_gains(s)
    fr, cp = s.friction, s.compensator

    def resolved(e) -> tuple:
        """Estimator ``e``'s Params with every gain resolved through the name table."""
        return e.Params(**{g.name: a(names.value(s, names.gain_key(e, g))) for g in e.gains})

    params = LoopParams(
        plant=model.params(s.plant, dtype),
        nominal=nominal,
        friction=friction.FrictionParams(
            *(a(getattr(fr, f)) for f in friction.FrictionParams._fields)
        ),
        friction_offset=a(fr.offset),
        filter=resolved(estimators.get("nlga")),
        estimators={
            name: estimators.get(name).params(dtype, **values) for name, values in gains.items()
        },
        gain=a(k),
        state_weight=a(s.controller.state_weight),
        input_weight=a(s.controller.input_weight),
        max_input=a(s.controller.max_input),
        model_compensator=resolved(estimators.get("model")),
        compensator=compensators.one_hot(cp.kind, dtype),
        switch_on=a(cp.switch_on),
        reference=reference.ReferenceParams(
            a(s.reference.amplitude), a(s.reference.period), a(s.reference.offset)
        ),
        noise_std=a(s.noise.state_std),
        disturbance_std=a(s.disturbance.std),
        initial_state=a(s.initial.state),
        sample_time=a(s.simulation.sample_time),
        window_start=a(names.value(s, "metrics.window_start")),
        window_stop=a(names.value(s, "metrics.window_stop")),
        state_limit=a(s.simulation.state_limit),
        recorded=_recorded(s, a),
    )
    config = LoopConfig(
        model,
        fr.model,
        s.reference.kind,
        s.n_steps,
        s.simulation.substeps,
        feedforward=s.reference.feedforward,
        lqr=s.controller.gain is None,
        saturated=math.isfinite(s.controller.max_input),
        smooth_friction=fr.smoothing > 0,
        friction_offset=fr.offset != 0 or cp.model_offset not in (None, 0.0),
        limited_states=tuple(j for j, v in enumerate(s.simulation.state_limit) if math.isfinite(v)),
        estimators=(estimators.get(cp.kind),) if cp.kind in compensators.RIVALS else (),
        recorded_input=s.controller.input == "recorded",
    )
    return ClosedLoop(config, params)


def _recorded(s: Scenario, a) -> reference.RecordedSignals | None:
    """The record's samples the scenario's loop follows (``None``: it follows none)."""
    wants_reference = s.reference.kind == "recorded"
    wants_input = s.controller.input == "recorded"
    if not (wants_reference or wants_input):
        return None
    record = s.record.load()
    for wanted, signal, key in (
        (wants_reference, record.reference, "reference.kind"),
        (wants_input, record.input, "controller.input"),
    ):
        if wanted and signal is None:
            role = key.split(".")[0]
            raise ScenarioError(
                f"{key} = 'recorded': the record {record.source!r} has no {role} column "
                f"(record.{role} = {getattr(s.record, role)!r})"
            )
    steps = s.simulation.sample_time / record.sample_time
    return reference.RecordedSignals(
        a(record.reference) if wants_reference else None,
        a(record.input) if wants_input else None,
        a(steps),
    )


def plant_friction(cfg: LoopConfig, p: LoopParams, x, z: Array) -> Array:
    """The friction force on the plant at state ``x`` and friction state ``z`` (with offset)."""
    v = x[cfg.plant.velocity_index]
    force = friction.friction_force(cfg.friction_model, v, z, p.friction, cfg.smooth_friction)
    return force + p.friction_offset if cfg.friction_offset else force


def _plant_rhs(cfg: LoopConfig, p: LoopParams, w: tuple, u: Array, d: Array) -> tuple:
    # The state as a tuple of scalars, not an (n + 1,) vector: under vmap each component is
    # then a contiguous batch array, and XLA fuses the stages without gathers or concatenations.
    n = cfg.plant.n_states
    x, z = w[:n], w[n]
    # Without the constant offset: integrate_plant takes it out of u once per sample.
    v = x[cfg.plant.velocity_index]
    f = friction.friction_force(cfg.friction_model, v, z, p.friction, cfg.smooth_friction)
    dz = friction.friction_state_rate(cfg.friction_model, v, z, p.friction, cfg.smooth_friction)
    return (*cfg.plant.vector_field(x, u, f, d, p.plant), dz)


def rk4_step(rhs, w, h: Array):
    """One classical Runge-Kutta step of ``dw/dt = rhs(w)``; ``w`` is an array or a pytree."""

    def axpy(a, b, s):
        return jax.tree.map(lambda ai, bi: ai + s * bi, a, b)

    k1 = rhs(w)
    k2 = rhs(axpy(w, k1, 0.5 * h))
    k3 = rhs(axpy(w, k2, 0.5 * h))
    k4 = rhs(axpy(w, k3, h))
    return jax.tree.map(
        lambda wi, a, b, c, e: wi + (h / 6.0) * (a + 2.0 * b + 2.0 * c + e), w, k1, k2, k3, k4
    )


def integrate_plant(cfg: LoopConfig, p: LoopParams, w, u: Array, d: Array):
    """Plant state and friction state ``w = [x, z]`` after one sample, ``cfg.substeps`` RK4.

    ``w`` is an ``(n + 1,)`` array (returns one) or a tuple of ``n + 1`` scalars (returns a
    tuple).
    """
    stacked = not isinstance(w, tuple)
    v = tuple(w[j] for j in range(cfg.plant.n_states + 1)) if stacked else w
    h = p.sample_time / cfg.substeps

    if cfg.friction_offset:  # the plant sees u - F: a constant part of F shifts u, once
        u = u - p.friction_offset

    def rhs(y):
        return _plant_rhs(cfg, p, y, u, d)

    if cfg.substeps <= 4:
        for _ in range(cfg.substeps):
            v = rk4_step(rhs, v, h)
    else:
        v = jax.lax.fori_loop(0, cfg.substeps, lambda _, y: rk4_step(rhs, y, h), v)
    return jnp.stack(v) if stacked else v


class LoopState(NamedTuple):
    """The closed loop between two samples: what :func:`init` returns and :func:`step`
    advances (a pytree; ``vmap`` it with the loop or the key)."""

    plant: tuple  # (x_1, ..., x_n, z): the plant's state and the friction state, scalars
    estimators: tuple  # the states of running_estimators(config), in order
    last_input: Array  # u of the previous sample (total variation of u)
    diverged: Array  # a limited state passed its limit (the run is frozen)
    nonfinite: Array  # the state went non-finite (the run is frozen)
    noise: object  # the noise stream's carried draw (jaxftc.streams), () for "block"


class StepOutput(NamedTuple):
    """What one :func:`step` produced: the trajectory's row at sample ``k`` and what the
    metrics read of it."""

    trajectory: Trajectory  # the row of sample k (scalars; state and measured_state (n,))
    failed: Array  # the run has failed (diverged or non-finite) by the end of sample k
    control_change: Array  # |u_k - u_{k-1}| (0 at k = 0)


def running_estimators(config: LoopConfig) -> tuple:
    """The estimators a loop of static ``config`` runs, each specialised to it: those that
    run always (the NLGA filter, the model-based compensator, the oracle), then
    ``config.estimators``."""
    always = [e for e in map(estimators.get, estimators.kinds()) if e.runs == "always"]
    return tuple(e.specialise(config) for e in (*always, *config.estimators))


def estimator_params(loop: ClosedLoop, estimator):
    """The ``Params`` of ``estimator`` in ``loop``."""
    p = loop.params
    if estimator.params_field is not None:
        return getattr(p, estimator.params_field)
    if estimator.name in p.estimators:
        return p.estimators[estimator.name]
    return estimator.Params()


class _Constants(NamedTuple):
    """What every step of one run reads and none changes, computed once per run."""

    coefficients: tuple  # of running_estimators, in order
    stream: object  # jaxftc.streams.constants of the key


def _constants(loop: ClosedLoop, key: Array) -> _Constants:
    p = loop.params
    coeffs = tuple(
        e.coefficients(estimator_params(loop, e), p.sample_time)
        for e in running_estimators(loop.config)
    )
    return _Constants(coeffs, streams.constants(loop.config.noise_stream, key))


def init(loop: ClosedLoop, key: Array) -> LoopState:
    """The loop's state before sample 0 for the run of ``key``: the plant at
    ``initial.state``, every estimator at rest, the noise stream started.

    With :func:`step`, a user's own loop: ``rollout`` is ``lax.scan`` of ``step`` from
    ``init`` (docs/examples/own_loop.py reproduces it exactly)."""
    return _init(loop, key, _constants(loop, key))


def _init(loop: ClosedLoop, key: Array, consts: _Constants) -> LoopState:
    cfg, p = loop.config, loop.params
    dtype = p.sample_time.dtype
    zero = jnp.zeros((), dtype)
    nx = cfg.plant.n_states
    false = jnp.zeros((), bool)
    states = tuple(
        e.init_state(estimator_params(loop, e), c, dtype)
        for e, c in zip(running_estimators(cfg), consts.coefficients, strict=True)
    )
    w0 = tuple(p.initial_state[j] for j in range(nx)) + (zero,)
    noise0 = streams.init(cfg.noise_stream, consts.stream, nx)
    return LoopState(w0, states, zero, false, false, noise0)


def step(loop: ClosedLoop, key: Array, state: LoopState, k: Array) -> tuple[LoopState, StepOutput]:
    """Advance the loop over sample ``k`` (``t_k = k T``), as :func:`rollout` does.

    Per sample: measure ``x_k + noise``; ``u_k = sat(-K (x_meas - x_ref) + F_comp)`` with the
    selected estimator's estimate (paper Fig. 2); update the estimators with
    ``(y_k, M1_k, M2(x_meas, u_k))``; integrate the plant over ``[t_k, t_k + T]`` by RK4 with
    ``u_k`` and ``d_k`` held. A run that diverged or went non-finite stays frozen.

    Args:
        loop: from :func:`build`; its noise stream must be ``per_step`` or ``counter``
            (``block`` draws the whole horizon up front: use :func:`rollout`).
        key: the run's PRNG key (the same at every sample).
        state: from :func:`init` or the previous step.
        k: the sample number, ``uint32``.

    Returns:
        ``(state at sample k + 1, StepOutput of sample k)``.
    """
    if loop.config.noise_stream == "block":
        raise ValueError(
            "noise_stream 'block' draws the whole horizon up front: step needs 'per_step' or "
            "'counter' (loop.with_config(noise_stream=...)), or use rollout"
        )
    k = jnp.asarray(k, jnp.uint32)
    t = k.astype(loop.params.sample_time.dtype) * loop.params.sample_time
    return _step(loop, _constants(loop, key), state, t, k, ())


def _step(loop, consts: _Constants, state: LoopState, t, k, noise_inputs):
    cfg, p = loop.config, loop.params
    plant = cfg.plant
    nx = plant.n_states
    dtype = p.sample_time.dtype
    zero = jnp.zeros((), dtype)
    noise_k, d_k, noise_next = streams.sample(
        cfg.noise_stream,
        consts.stream,
        state.noise,
        k,
        noise_inputs,
        p.noise_std,
        p.disturbance_std,
        dtype,
    )
    x, z = state.plant[:nx], state.plant[nx]
    xm = tuple(x[j] + noise_k[j] for j in range(nx))
    if cfg.reference == "recorded":
        r, slope = reference.recorded(p.recorded.reference, k.astype(dtype) * p.recorded.steps)
        # The slope is per record sample: the rate is slope / (T / steps).
        r_dot = slope * p.recorded.steps / p.sample_time if cfg.feedforward else zero * r
    elif cfg.feedforward:
        r, r_dot = reference.position_and_velocity(cfg.reference, t, p.reference)
    else:
        r = reference.position(cfg.reference, t, p.reference)
        r_dot = jnp.zeros_like(r)
    x_ref = plant.reference_state(r, r_dot)
    feedback = p.gain[0] * (xm[0] - x_ref[0])
    for j in range(1, nx):
        feedback = feedback + p.gain[j] * (xm[j] - x_ref[j])

    # Estimate, from the states before this sample's update.
    f_true = plant_friction(cfg, p, x, z)
    sample = Sample(xm, f_true)
    running = running_estimators(cfg)
    estimates, states = {}, []
    for e, s, c in zip(running, state.estimators, consts.coefficients, strict=True):
        f, s = e.estimate(s, sample, c)
        estimates[e.name] = f
        states.append(s)
    f_est = compensators.select(p.compensator, estimates)
    f_comp = jnp.where(t >= p.switch_on, f_est, zero)

    # Control, then the channel (paper Eq. 13-15) with u_k applied over the sample.
    u = f_comp - feedback
    if cfg.recorded_input:
        u = reference.recorded(p.recorded.input, k.astype(dtype) * p.recorded.steps)[0]
    if cfg.saturated:
        u = jnp.clip(u, -p.max_input, p.max_input)
    out = decoupled_output(plant)
    m1, m2 = out.m1(xm, p.nominal), out.m2(xm, u, p.nominal)
    y = out.output(xm, p.nominal)
    states = tuple(
        e.update(s, y, m1, m2, c)
        for e, s, c in zip(running, states, consts.coefficients, strict=True)
    )

    # Integrate; a failed run is frozen where it failed, so one bad run cannot poison a batch.
    w_next = integrate_plant(cfg, p, state.plant, u, d_k)
    finite = jnp.isfinite(w_next[0])
    for wi in w_next[1:]:
        finite = finite & jnp.isfinite(wi)
    nonfinite = state.nonfinite | ~finite
    diverged = state.diverged
    for j in cfg.limited_states:
        diverged = diverged | (jnp.abs(x[j]) > p.state_limit[j])
    failed = nonfinite | diverged
    w_next = tuple(jnp.where(failed, a, b) for a, b in zip(state.plant, w_next, strict=True))

    row = Trajectory(
        t,
        jnp.stack(x),
        jnp.stack(xm),
        plant.tracked_output(x),
        r,
        u,
        f_true,
        estimates["nlga"],
        estimates["model"],
        f_comp,
        d_k,
        state.estimators[[e.name for e in running].index("nlga")].covariance,
        plant.excursion(x),
        f_est,
    )
    change = jnp.where(t > 0, jnp.abs(u - state.last_input), zero)
    new = LoopState(w_next, states, u, diverged, nonfinite, noise_next)
    return new, StepOutput(row, failed, change)


def _accumulate(acc, p: LoopParams, out: StepOutput):
    """The metrics' running sums after one step (jaxftc.metrics)."""
    row, failed = out.trajectory, out.failed
    t = row.time
    return accumulate(
        acc,
        in_window=(t >= p.window_start) & (t < p.window_stop) & ~failed,
        before=(t < p.switch_on) & ~failed,
        tracking_error=row.output - row.reference,
        estimate_error=row.friction_estimate - row.friction,
        model_estimate_error=row.model_friction_estimate - row.friction,
        compensator_estimate_error=row.estimate - row.friction,
        excursion=jnp.where(failed, jnp.zeros_like(row.excursion), row.excursion),
        control=row.control,
        control_change=out.control_change,
    )


def _keep(kept, k, out: StepOutput, every: int):
    """The applied estimate's error written into slot ``k // every`` every ``every`` samples
    (in place: XLA updates the carry's buffer)."""
    slot = k // jnp.uint32(every)
    now = jnp.where(
        k % jnp.uint32(every) == 0,
        out.trajectory.estimate - out.trajectory.friction,
        jax.lax.dynamic_index_in_dim(kept, slot, keepdims=False),
    )
    return jax.lax.dynamic_update_index_in_dim(kept, now, slot, 0)


def _simulate(
    loop: ClosedLoop,
    key: Array,
    record: bool,
    every: int = 1,
    remat: bool = False,
    keep_every: int = 0,
):
    cfg, p = loop.config, loop.params
    for name, value in (("every", every), ("keep_every", keep_every or 1)):
        if value < 1 or cfg.n_steps % value:
            raise ValueError(
                f"{name} = {value!r}: must be a positive divisor of the number of steps "
                f"{cfg.n_steps}"
            )
    dtype = p.sample_time.dtype
    n = cfg.n_steps
    times = jnp.arange(n, dtype=dtype) * p.sample_time
    consts = _constants(loop, key)
    noise_inputs = streams.block_inputs(
        cfg.noise_stream, key, n, cfg.plant.n_states, p.noise_std, p.disturbance_std, dtype
    )

    def body(carry, inputs):
        state, acc, kept = carry
        t, k, *block = inputs
        state, out = _step(loop, consts, state, t, k, tuple(block))
        acc = _accumulate(acc, p, out)
        if keep_every:
            kept = _keep(kept, k, out, keep_every)
        return (state, acc, kept), (out.trajectory if record else None)

    kept0 = jnp.zeros((n // keep_every,), dtype) if keep_every else ()
    carry0 = _batched_from_the_start((_init(loop, key, consts), accumulator(dtype), kept0), p, key)
    # Rematerialising the step keeps only the carry per step for the backward pass.
    body = jax.checkpoint(body) if remat else body
    inputs = (times, jnp.arange(n, dtype=jnp.uint32), *noise_inputs)
    if record and every > 1:
        blocks = jax.tree.map(lambda a: a.reshape((n // every, every) + a.shape[1:]), inputs)

        def block(c, xs):
            c, ys = jax.lax.scan(body, c, xs)
            return c, jax.tree.map(lambda y: y[0], ys)

        final, traj = jax.lax.scan(block, carry0, blocks)
    else:
        final, traj = jax.lax.scan(body, carry0, inputs)
    state, acc, kept = final
    metrics = finalize(acc, state.diverged, state.nonfinite)
    if keep_every:
        return (times[::keep_every], kept), metrics
    return traj, metrics


def _batched_from_the_start(carry, p: LoopParams, key: Array):
    """``carry`` (the loop state, the metrics' sums, the kept samples) with an exact zero made
    of every parameter and the key added to each value but the noise's: the same numbers, but
    batched from the first step wherever a parameter or the key is.

    Why: under ``vmap`` a ``lax.scan`` finds which carried values are batched by batching its
    step again until none changes, one more pass over the whole step per link of the chain
    from a batched parameter (or key) through ``u`` to each state. Every carried value but the
    noise ends batched wherever a parameter or the key is; starting them so makes one pass
    enough. The Monte Carlo's chunk (two nested ``vmap``): 6 passes, 1.1 s of its 1.4 s trace,
    paid by every run, compiled program cached or not; 2 passes with this. The noise is left as
    it was: shared by the compensators of a run, unbatched over them. A value batched here
    that would not have been otherwise only costs its computation per batch element."""
    # One element of each array is enough (a batched array is batched in all its elements),
    # as 32 bits "and" 0: XLA folds it to a constant (the Monte Carlo's chunk compiles to
    # 7167 HLO ops against 7168 without, the same results to the bit).
    typed = jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
    words = [jnp.ravel(jax.random.key_data(key) if typed else key)[0].astype(jnp.uint32)]
    for leaf in jax.tree.leaves(p):
        leaf = jnp.asarray(leaf)
        if jnp.issubdtype(leaf.dtype, jnp.floating) and leaf.size:
            first = jax.lax.stop_gradient(jnp.ravel(leaf)[0]).astype(jnp.float32)
            words.append(jax.lax.bitcast_convert_type(first, jnp.uint32))
    zero = reduce(jnp.bitwise_or, words) & np.uint32(0)

    def tie(value):
        if value.dtype == jnp.bool_:
            return value | (zero != 0)
        return value + zero.astype(value.dtype)

    state, acc, kept = carry
    state = LoopState(
        **{k: v if k == "noise" else jax.tree.map(tie, v) for k, v in state._asdict().items()}
    )
    return state, jax.tree.map(tie, acc), jax.tree.map(tie, kept)


def rollout(
    loop: ClosedLoop, key: Array, every: int = 1, remat: bool = False
) -> tuple[Trajectory, Metrics]:
    """Simulate the closed loop once.

    Args:
        loop: from :func:`build`.
        key: PRNG key of the noise and disturbance realisation.
        every: record every ``every``-th sample only (static; must divide ``n_steps``).
            Metrics always use every sample.
        remat: rematerialise each step in the backward pass (``jax.checkpoint``, static):
            gradient memory becomes the carry per step instead of every intermediate.

    Returns:
        ``(trajectory, metrics)``; the trajectory has ``n_steps // every`` samples.
    """
    return _simulate(loop, key, record=True, every=every, remat=remat)


def rollout_metrics(loop: ClosedLoop, key: Array, remat: bool = False) -> Metrics:
    """:func:`rollout` without storing the trajectory.

    With the default per-step noise the forward pass needs memory independent of the horizon.
    Under ``jax.grad`` the scan keeps one carry per step (linear in the horizon);
    ``remat=True`` makes that carry all it keeps (about 6x less than without)."""
    return _simulate(loop, key, record=False, remat=remat)[1]


def rollout_estimate_error(
    loop: ClosedLoop, key: Array, every: int
) -> tuple[tuple[Array, Array], Metrics]:
    """:func:`rollout_metrics`, and the error of the friction estimate the compensator applies
    (``Trajectory.estimate - Trajectory.friction``) at every ``every``-th sample.

    The samples are kept in the scan's carry (one element written per step), so the record
    costs about what the metrics alone cost: the Monte Carlo's envelope. ``rollout(every=E)``
    gives the same samples (same noise; equal up to float rounding of the compiled program)
    with the whole trajectory.

    Args:
        every: static; must divide the number of steps.

    Returns:
        ``((time, error), metrics)``, ``time`` and ``error`` of shape ``(n_steps // every,)``.
    """
    return _simulate(loop, key, record=False, keep_every=every)


_rollout_jit = jax.jit(rollout, static_argnames=("every", "remat"))


def simulate(scenario: Scenario, key: Array | None = None, dtype=None):
    """Build and run one scenario (jitted), key from ``scenario.simulation.seed`` by default.

    Returns:
        ``(trajectory, metrics)`` as NumPy arrays.
    """
    loop = build(scenario, dtype)
    key = jax.random.key(scenario.simulation.seed) if key is None else key
    traj, metrics = _rollout_jit(loop, key)
    return jax.tree.map(np.asarray, traj), jax.tree.map(np.asarray, metrics)
