"""The closed loop of paper Fig. 2 as one pure function: plant + friction + NLGA filter + state
feedback + compensator, sampled-data, rolled out with ``lax.scan``, for any
:class:`~jaxftc.plants.Plant`.

:func:`build` turns a validated :class:`~jaxftc.scenario.Scenario` into a :class:`ClosedLoop`
pytree: its leaves are every float of the scenario (plant and nominal parameters, friction,
filter gains, feedback gain, noise levels, ...) and its static part is what changes shapes or
code paths (the plant, model choices, number of steps, substeps). :func:`rollout`
``(loop, key)`` is pure: it compiles once per static part, ``vmap``s over keys and over any
leaf, and is differentiable with respect to every leaf (use ``friction.smoothing > 0`` for
gradients through the friction).

Timing, per sample ``k`` (``t_k = k T``): measure ``x_k + noise``; ``u_k = sat(-K (x_meas -
x_ref) + F_comp)`` with the filter's estimate from the samples before ``k`` (``sat`` clips to
``controller.max_input``); update the filter with ``(y_k, M1_k, M2(x_meas, u_k))``; integrate
the plant over ``[t_k, t_k + T]`` by RK4 with ``u_k`` and the disturbance ``d_k`` held.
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
from . import compensators, estimators, friction, lqr, nlga, noise, reference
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
    model_compensator: compensators.ModelCompensatorParams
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
    """The rival estimators (:mod:`jaxftc.estimators`) this program runs beside the NLGA filter
    (which always runs: the metrics report its estimate). Static: a scenario compiles in only
    the one its ``compensator.kind`` selects, so the NLGA-only loop costs what it did."""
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

    names = model.parameter_names
    nominal64 = tuple(float(getattr(s.nominal, k)) for k in names)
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
    start, stop = s.window

    def follow(value, default):
        return a(default if value is None else value)

    params = LoopParams(
        plant=model.params(s.plant, dtype),
        nominal=nominal,
        friction=friction.FrictionParams(
            a(fr.coulomb),
            a(fr.static),
            a(fr.viscous),
            a(fr.stribeck_velocity),
            a(fr.smoothing),
            a(fr.lugre_stiffness),
            a(fr.lugre_damping),
        ),
        friction_offset=a(fr.offset),
        filter=af.FilterParams(
            a(s.filter.forgetting_factor),
            a(s.filter.bandwidth),
            a(s.filter.initial_covariance),
            a(s.filter.max_covariance),
        ),
        estimators={
            name: estimators.get(name).params(dtype, **values) for name, values in gains.items()
        },
        gain=a(k),
        state_weight=a(s.controller.state_weight),
        input_weight=a(s.controller.input_weight),
        max_input=a(s.controller.max_input),
        model_compensator=compensators.ModelCompensatorParams(
            coulomb=follow(cp.model_coulomb, fr.coulomb),
            viscous=follow(cp.model_viscous, fr.viscous),
            bandwidth=follow(cp.model_bandwidth, s.filter.bandwidth),
            smoothing=a(fr.smoothing),
            offset=follow(cp.model_offset, fr.offset),
        ),
        compensator=compensators.one_hot(cp.kind, dtype),
        switch_on=a(cp.switch_on),
        reference=reference.ReferenceParams(
            a(s.reference.amplitude), a(s.reference.period), a(s.reference.offset)
        ),
        noise_std=a(s.noise.state_std),
        disturbance_std=a(s.disturbance.std),
        initial_state=a(s.initial.state),
        sample_time=a(s.simulation.sample_time),
        window_start=a(start),
        window_stop=a(stop),
        state_limit=a(s.simulation.state_limit),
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
    )
    return ClosedLoop(config, params)


def estimator_gains(scenario: Scenario) -> dict[str, dict[str, float]]:
    """Every rival estimator's gains for ``scenario``, the derived defaults resolved.

    A gain the scenario leaves unset (``None``) is derived from the nominal model's channel at
    its LQR equilibrium ``x0`` and the scenario, at :data:`jaxftc.estimators.COMPARABLE_BANDWIDTH`
    ``w = 12 rad/s`` (docs/model.md, "Rival estimators"):

    - ``kalman.output_noise``: ``r = sum_i (dy/dx_i)^2 sigma_i^2``, the measurement noise seen in
      ``y`` (floored at ``(1e-6 sum_i |dy/dx_i| scale_i)^2`` for a noise-free scenario);
    - ``kalman.friction_intensity``: ``q_f`` for a Butterworth estimate at ``w``
      (:func:`jaxftc.estimators.kalman.friction_intensity_for_bandwidth`);
    - ``kalman.initial_friction_variance``: ``F^2`` with ``F = max(Fc, Fs) + |offset|`` (1 if 0);
    - ``super_twisting.derivative_bound``: ``L = w |M1(x0)| F``: the channel's fault term
      ``M1 f`` may sweep the breakaway force in ``1/w`` s;
    - ``super_twisting.smoothing``: ``eps = sqrt(r)``, a boundary layer as wide as the noise in
      ``y`` (less chattering, and useful gradients for tuning; 0 is the exact sign).

    Derived values are rounded to 4 significant digits (they do not depend on the dtype).

    Returns:
        ``{estimator: {gain: value}}`` (plain floats).
    """
    s = scenario
    given = {
        name: {g.name: getattr(getattr(s, name), g.name) for g in estimators.get(name).gains}
        for name in estimators.names()
    }
    if all(v is not None for gains in given.values() for v in gains.values()):
        return given
    model = s.plant_model
    nominal = model.params(s.nominal)
    x0, _ = model.equilibrium(nominal)
    x0 = jnp.asarray(np.asarray(x0, np.float64), nominal[0].dtype)
    m1, dy = _channel_at(model, nominal, x0)
    m1, dy = abs(float(m1)), np.asarray(dy, np.float64)
    sigma = np.asarray(s.noise.state_std, np.float64)
    floor = (1e-6 * float(np.sum(np.abs(dy) * np.asarray(model.state_scale()))) or 1e-12) ** 2
    r = max(float(np.sum((dy * sigma) ** 2)), floor)
    fr = s.friction
    force = max(fr.coulomb, fr.static) + abs(fr.offset) or 1.0
    w = estimators.COMPARABLE_BANDWIDTH
    kalman = given["kalman"]
    if kalman["output_noise"] is None:
        kalman["output_noise"] = _round(r)
    if kalman["friction_intensity"] is None:
        kalman["friction_intensity"] = _round(
            float(
                estimators.kalman.friction_intensity_for_bandwidth(
                    w, m1, kalman["output_noise"], s.simulation.sample_time
                )
            )
        )
    if kalman["initial_friction_variance"] is None:
        kalman["initial_friction_variance"] = _round(force**2)
    st = given["super_twisting"]
    if st["derivative_bound"] is None:
        st["derivative_bound"] = _round(w * m1 * force)
    if st["smoothing"] is None:
        st["smoothing"] = _round(math.sqrt(r))
    return given


@partial(jax.jit, static_argnums=0)
def _channel_at(model: Plant, nominal, x0):
    # ``M1`` and the output's gradient at x0, as one compiled program (eagerly, every
    # primitive compiles on its own: about a second of a build).
    out = decoupled_output(model)
    n = model.n_states
    m1 = out.m1(tuple(x0[j] for j in range(n)), nominal)
    dy = jax.grad(lambda x: out.output(tuple(x[j] for j in range(n)), nominal))(x0)
    return m1, dy


def _round(value: float) -> float:
    return float(f"{value:.4g}")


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


class _Carry(NamedTuple):
    w: tuple  # (x_1, ..., x_n, z), scalars
    filter: af.FilterState
    estimators: tuple  # states of config.estimators, in order
    last_input: Array  # u of the previous sample (total variation of u)
    model_velocity: Array
    acc: object
    diverged: Array
    nonfinite: Array
    draw: tuple  # per_step/counter noise: sample k's n + 1 standard normals (float32), else ()
    next_key: object  # per_step noise: noise.sample_key(key, k + 1), else ()
    kept: object = ()  # with keep_every = E: the applied estimate's error every E samples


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
    plant = cfg.plant
    nx = plant.n_states
    n = cfg.n_steps
    times = jnp.arange(n, dtype=dtype) * p.sample_time
    per_step = cfg.noise_stream == "per_step"
    counter = cfg.noise_stream == "counter"
    if counter:
        run_words = noise.counter_key(key)
    if per_step or counter:
        noise_inputs = (jnp.arange(n, dtype=jnp.uint32),)
    else:
        k_noise, k_dist = jax.random.split(key)
        # Drawn in float32 whatever the dtype, so float32 and float64 runs of one key see the
        # same noise and disturbance (the per-run comparison between dtypes is then meaningful).
        state_noise = jax.random.normal(k_noise, (n, nx), jnp.float32).astype(dtype)
        noise_inputs = (
            state_noise * p.noise_std[None, :],
            jax.random.normal(k_dist, (n,), jnp.float32).astype(dtype) * p.disturbance_std,
        )
        if keep_every:  # the sample index, for the kept samples
            noise_inputs += (jnp.arange(n, dtype=jnp.uint32),)
    coeffs = af.discretize(p.filter, p.sample_time)
    rivals = cfg.estimators
    rival_coeffs = tuple(e.coefficients(p.estimators[e.name], p.sample_time) for e in rivals)
    model_decay = compensators.model_velocity_decay(p.model_compensator, p.sample_time)
    out = decoupled_output(plant)
    zero = jnp.zeros((), dtype)
    vi = plant.velocity_index

    def step(c: _Carry, inputs):
        if per_step or counter:
            t, k = inputs
            # = jax.random.normal(fold_in(key, k), (n + 1,), float32) (jaxftc.noise),
            # pipelined: sample k's draw was made in step k - 1 and sample k + 2's key is made
            # now. Values carried by the loop are computed once per step; XLA:CPU would
            # otherwise copy the hashes into every kernel that reads the measurement (about
            # 3x slower).
            draw = [v.astype(dtype) for v in c.draw]
            if counter:  # pipelined the same way (measured: as fast as drawing in the step)
                next_draw = noise.counter_normals(run_words, k + jnp.uint32(1), nx + 1)
                next_key = ()
            else:
                next_draw = noise.sample_normals(c.next_key, nx + 1)
                next_key = noise.sample_key(key, k + jnp.uint32(2))
            noise_k = tuple(draw[j] * p.noise_std[j] for j in range(nx))
            d_k = draw[nx] * p.disturbance_std
        else:
            t, noise_k, d_k, *index = inputs
            k = index[0] if index else None
            next_draw = next_key = ()
        x, z = c.w[:nx], c.w[nx]
        xm = tuple(x[j] + noise_k[j] for j in range(nx))
        if cfg.feedforward:
            r, r_dot = reference.position_and_velocity(cfg.reference, t, p.reference)
        else:
            r = reference.position(cfg.reference, t, p.reference)
            r_dot = jnp.zeros_like(r)
        x_ref = plant.reference_state(r, r_dot)
        feedback = p.gain[0] * (xm[0] - x_ref[0])
        for j in range(1, nx):
            feedback = feedback + p.gain[j] * (xm[j] - x_ref[j])
        f_nlga = af.friction_estimate(c.filter)
        v_model = compensators.model_velocity_update(
            c.model_velocity, xm[vi], p.model_compensator, p.sample_time, decay=model_decay
        )
        f_model = compensators.model_friction(v_model, p.model_compensator, cfg.smooth_friction)
        if cfg.friction_offset:
            f_model = f_model + p.model_compensator.offset
        f_true = plant_friction(cfg, p, x, z)
        on = t >= p.switch_on
        estimates = {"nlga": f_nlga, "model": f_model, "oracle": f_true}
        for e, state in zip(rivals, c.estimators, strict=True):
            estimates[e.name] = e.friction_estimate(state)
        f_est = compensators.select(p.compensator, estimates)
        f_comp = jnp.where(on, f_est, zero)
        u = f_comp - feedback
        if cfg.saturated:
            u = jnp.clip(u, -p.max_input, p.max_input)
        # M1, M2 of the generic design (paper Eq. 14-15), by forward-mode autodiff.
        m1, m2 = out.m1(xm, p.nominal), out.m2(xm, u, p.nominal)
        y = out.output(xm, p.nominal)
        filt = af.update(c.filter, y, m1, m2, coeffs)
        rival_states = tuple(
            e.update(state, y, m1, m2, k)
            for e, state, k in zip(rivals, c.estimators, rival_coeffs, strict=True)
        )
        w_next = integrate_plant(cfg, p, c.w, u, d_k)
        # A failed run is frozen where it failed, so one bad run cannot poison a batch.
        finite = jnp.isfinite(w_next[0])
        for wi in w_next[1:]:
            finite = finite & jnp.isfinite(wi)
        nonfinite = c.nonfinite | ~finite
        diverged = c.diverged
        for j in cfg.limited_states:
            diverged = diverged | (jnp.abs(x[j]) > p.state_limit[j])
        failed = nonfinite | diverged
        w_next = tuple(jnp.where(failed, a, b) for a, b in zip(c.w, w_next, strict=True))
        y_track = plant.tracked_output(x)
        excursion = plant.excursion(x)
        acc = accumulate(
            c.acc,
            in_window=(t >= p.window_start) & (t < p.window_stop) & ~failed,
            before=(t < p.switch_on) & ~failed,
            tracking_error=y_track - r,
            estimate_error=f_nlga - f_true,
            model_estimate_error=f_model - f_true,
            compensator_estimate_error=f_est - f_true,
            excursion=jnp.where(failed, zero, excursion),
            control=u,
            control_change=jnp.where(t > 0, jnp.abs(u - c.last_input), zero),
        )
        kept = c.kept
        if keep_every:  # in place, one element per step (XLA updates the carry's buffer)
            slot = k // jnp.uint32(keep_every)
            now = jnp.where(
                k % jnp.uint32(keep_every) == 0,
                f_est - f_true,
                jax.lax.dynamic_index_in_dim(kept, slot, keepdims=False),
            )
            kept = jax.lax.dynamic_update_index_in_dim(kept, now, slot, 0)
        carry = _Carry(
            w_next,
            filt,
            rival_states,
            u,
            v_model,
            acc,
            diverged,
            nonfinite,
            next_draw,
            next_key,
            kept,
        )
        if not record:
            return carry, None
        return carry, Trajectory(
            t,
            jnp.stack(x),
            jnp.stack(xm),
            y_track,
            r,
            u,
            f_true,
            f_nlga,
            f_model,
            f_comp,
            d_k,
            c.filter.covariance,
            excursion,
            f_est,
        )

    w0 = tuple(p.initial_state[j] for j in range(nx)) + (zero,)
    false = jnp.zeros((), bool)
    if per_step:
        draw0 = noise.step_normals(key, jnp.uint32(0), nx + 1)
        key1 = noise.sample_key(key, jnp.uint32(1))
    elif counter:
        draw0, key1 = noise.counter_normals(run_words, jnp.uint32(0), nx + 1), ()
    else:
        draw0 = key1 = ()
    states0 = tuple(
        e.init(p.estimators[e.name], k) for e, k in zip(rivals, rival_coeffs, strict=True)
    )
    kept0 = jnp.zeros((n // keep_every,), dtype) if keep_every else ()
    carry0 = _Carry(
        w0,
        af.init(p.filter),
        states0,
        zero,
        zero,
        accumulator(dtype),
        false,
        false,
        draw0,
        key1,
        kept0,
    )
    carry0 = _batched_from_the_start(carry0, p, key)
    # Rematerialising the step keeps only the carry per step for the backward pass.
    body = jax.checkpoint(step) if remat else step
    inputs = (times, *noise_inputs)
    if record and every > 1:
        blocks = jax.tree.map(lambda a: a.reshape((n // every, every) + a.shape[1:]), inputs)

        def block(c, xs):
            c, ys = jax.lax.scan(body, c, xs)
            return c, jax.tree.map(lambda y: y[0], ys)

        final, traj = jax.lax.scan(block, carry0, blocks)
    else:
        final, traj = jax.lax.scan(body, carry0, inputs)
    metrics = finalize(final.acc, final.diverged, final.nonfinite)
    if keep_every:
        return (times[::keep_every], final.kept), metrics
    return traj, metrics


def _batched_from_the_start(carry: _Carry, p: LoopParams, key: Array) -> _Carry:
    """``carry`` with an exact zero made of every parameter and the key added to each value
    but the noise's: the same numbers, but batched from the first step wherever a parameter or
    the key is.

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

    noise = ("draw", "next_key")  # left as they were
    fields = carry._asdict().items()
    return _Carry(**{k: v if k in noise else jax.tree.map(tie, v) for k, v in fields})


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
