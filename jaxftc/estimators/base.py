"""What a friction estimator is: one protocol for every compensator of the loop.

Every compensator the scenario's ``compensator.kind`` selects is an :class:`Estimator`: the
paper's NLGA adaptive filter (``nlga``), the model-based Coulomb + viscous compensator
(``model``), the true friction (``oracle``, an unbuildable reference), no compensation
(``none``), and the rival estimators on the NLGA decoupled channel (``eso``, ``dob``,
``kalman``, ``super_twisting``). A user's own is one subclass registered with
:func:`jaxftc.estimators.register`; the scenario section of its gains, the compensator kinds,
the selector, the tools' default lists, plot colours and derived gains are read from it.

Per sample ``k`` the loop calls, in this order:

1. :meth:`Estimator.estimate` ``(state, sample, coeffs) -> (F_hat, state)``: the friction
   force estimate applied at sample ``k`` (``u_k = u_LQR + F_hat``), from the state before
   sample ``k``'s update and the sample's measurement (:class:`Sample`). A channel estimator
   returns :meth:`Estimator.friction_estimate` of its state (it cannot use ``u_k`` yet); the
   model-based compensator filters the measured velocity first; the oracle reads the true
   friction.
2. :meth:`Estimator.update` ``(state, y_k, M1_k, M2_k, coeffs) -> state``: the state at
   sample ``k + 1`` from the decoupled channel ``dy/dt = M1 f + M2`` (paper Eq. 13-15, ``M2_k``
   with ``u_k`` applied over the sample; no disturbance term: the NLGA design removed it).
   Estimators that do not read the channel keep their state.

The estimate is ``F_hat = -f_hat`` (the fault is ``f = -F``); all start at ``f_hat = 0``.

An estimator is a value: a frozen dataclass (hashable, so it can sit in a static
:class:`~jaxftc.rollout.LoopConfig`; its fields, if any, are static options), whose gains are a
``Params`` NamedTuple of arrays (pytree leaves: ``jit``, ``vmap`` and ``grad`` see them), whose
per-rollout constants are derived once by :meth:`Estimator.coefficients`, and whose state is a
NamedTuple (or any pytree).
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array


@dataclasses.dataclass(frozen=True)
class Gain:
    """One gain of an estimator, as a scenario key ``[estimator.<name>] <gain> = ...``."""

    name: str
    default: float | None  # None: derived at build from the plant and scenario (doc says how)
    unit: str
    doc: str
    nonnegative: bool = False  # 0 allowed (else strictly positive)
    follows: str | None = None
    """Scenario key (``section.key``) whose value an unset gain takes (the model-based
    compensator's ``coulomb`` follows ``friction.coulomb``); ``None``: derived or required."""
    allow_inf: bool = False  # inf allowed (a bound that is off)
    real: bool = False  # any sign allowed (an offset force)
    scenario: bool = True  # False: no scenario key, always the value it follows
    tuned: bool = True
    """Whether ``jaxftc compare`` tunes it (when positive in the scenario: the tuner works in
    log space); False for a gain another one makes redundant or that sets no bandwidth."""


class Sample(NamedTuple):
    """What the loop knows at sample ``k`` before choosing ``u_k``."""

    measured_state: tuple  # x_k + noise, one scalar per state
    true_friction: Array  # the plant's friction force at x_k, N (only the oracle reads it)


class Channel(NamedTuple):
    """The nominal model's decoupled channel at its LQR equilibrium, for derived gains
    (:meth:`Estimator.derive`; docs/model.md, "Rival estimators")."""

    m1: float  # |M1(x0)|
    output_noise: float  # r = sum_i (dy/dx_i)^2 sigma_i^2, floored for a noise-free scenario
    force: float  # F = max(Fc, Fs) + |offset| (1 if 0), N
    bandwidth: float  # w, rad/s: jaxftc.estimators.COMPARABLE_BANDWIDTH
    sample_time: float  # T, s


def round4(value: float) -> float:
    """A derived gain rounded to 4 significant digits (it does not depend on the dtype)."""
    return float(f"{value:.4g}")


class Estimator(abc.ABC):
    """A friction estimator (a compensator of the loop).

    Subclasses are ``@dataclasses.dataclass(frozen=True)`` and set the class attributes
    :attr:`name`, :attr:`gains` and :attr:`Params` (a NamedTuple whose fields are the gains'
    names, in order); a channel estimator implements :meth:`coefficients`, :meth:`init`,
    :meth:`update` and :meth:`friction_estimate`.
    """

    name: ClassVar[str]
    gains: ClassVar[tuple[Gain, ...]] = ()
    Params: ClassVar[type]
    divides_by_m1: ClassVar[bool] = False
    """Whether the estimate is ``(...) / M1``: then ``M1`` must keep one sign over the plant's
    operating states (:func:`jaxftc.estimators.check_channel`)."""
    runs: ClassVar[str] = "selected"
    """When the loop runs it: ``"selected"`` (compiled in only when ``compensator.kind``
    selects it or a batch over compensators includes it), ``"always"`` (every loop: the NLGA
    filter and the model-based compensator, whose estimates the metrics report) or ``"never"``
    (``none``: nothing to estimate)."""
    buildable: ClassVar[bool] = True
    """False for a reference no controller can run (the oracle reads the true friction)."""
    section: ClassVar[str | None] = None
    """Scenario section of its gains (default: its name); ``key_prefix`` is put before each
    gain's name there (the model-based compensator's gains are ``[compensator] model_*``)."""
    key_prefix: ClassVar[str] = ""
    params_field: ClassVar[str | None] = None
    """Field of :class:`~jaxftc.rollout.LoopParams` holding its ``Params`` (default: the entry
    ``LoopParams.estimators[name]``)."""
    color: ClassVar[str | None] = None
    """Matplotlib colour of its curves (default: one picked from its name)."""
    doc: ClassVar[str] = ""
    """One line for tables and help texts."""

    @property
    def scenario_section(self) -> str:
        return self.section or self.name

    def gain_key(self, gain: str) -> str:
        """The scenario key ``section.key`` of ``gain``."""
        return f"{self.scenario_section}.{self.key_prefix}{gain}"

    def specialise(self, config) -> Estimator:
        """The estimator a loop of static ``config`` (:class:`~jaxftc.rollout.LoopConfig`)
        runs: itself, or a copy with static options taken from the loop's (the model-based
        compensator's exact or smooth sign)."""
        return self

    def derive(self, gains: dict, channel: Channel) -> dict:
        """``gains`` (name -> value, ``None`` for unset) with the derived defaults filled in
        from ``channel``; plain floats. Default: unchanged."""
        return gains

    def estimate(self, state, sample: Sample, coeffs) -> tuple[Array, Any]:
        """The estimate ``F_hat`` applied at sample ``k`` and the state (see the module
        docstring). Default: a channel estimator's :meth:`friction_estimate`."""
        return self.friction_estimate(state), state

    def init_state(self, params: NamedTuple, coeffs: Any, dtype) -> Any:
        """The state before the first sample of a loop in ``dtype``. Default: :meth:`init`."""
        return self.init(params, coeffs)

    def coefficients(self, params: NamedTuple, sample_time: Array) -> Any:
        """Per-rollout constants of the discretisation at sample time ``T`` (s), a pytree."""
        return ()

    def init(self, params: NamedTuple, coeffs: Any) -> NamedTuple:
        """The state before the first sample (``f_hat = 0``)."""
        return ()

    def update(
        self, state: NamedTuple, output: Array, m1: Array, m2: Array, coeffs: Any
    ) -> NamedTuple:
        """The state at sample ``k + 1`` from the state at sample ``k`` and sample ``k``'s
        ``y_k``, ``M1_k``, ``M2_k`` (scalars). Default: unchanged (does not read the
        channel)."""
        return state

    def friction_estimate(self, state: NamedTuple) -> Array:
        """Friction force estimate ``F_hat = -f_hat`` held over the next sample (a channel
        estimator's; others implement :meth:`estimate`)."""
        raise NotImplementedError(f"{self.name}: no estimate from the channel state alone")

    def params(self, dtype=jnp.float64, **gains) -> NamedTuple:
        """``Params`` from keyword gains (missing ones take :attr:`gains`' numeric defaults)."""
        values = {}
        for g in self.gains:
            value = gains.pop(g.name, g.default)
            if value is None:
                raise ValueError(f"{self.name}: gain {g.name!r} has no default: give it")
            values[g.name] = jnp.asarray(value, dtype)
        if gains:
            raise ValueError(f"{self.name}: unknown gains {', '.join(sorted(gains))}")
        return self.Params(**values)

    def run(
        self,
        params: NamedTuple,
        output: Array,
        m1: Array,
        m2: Array,
        sample_time: float | Array,
        state: NamedTuple | None = None,
    ) -> tuple[Array, NamedTuple]:
        """Run the estimator over a recorded stream, on its own.

        Args:
            params: gains.
            output, m1, m2: streams of ``y``, ``M1``, ``M2``, shape ``(n_samples,)``.
            sample_time: ``T``, s.
            state: initial state; default :meth:`init`.

        Returns:
            ``(friction_estimates, final_state)``: the estimate before each sample's update
            (what a controller at that sample uses), shape ``(n_samples,)``, and the state after
            the last sample.
        """
        output = jnp.asarray(output)
        coeffs = self.coefficients(params, jnp.asarray(sample_time, output.dtype))
        state = self.init(params, coeffs) if state is None else state

        def step(s, inputs):
            y, a, b = inputs
            return self.update(s, y, a, b, coeffs), self.friction_estimate(s)

        final, estimates = jax.lax.scan(step, state, (output, jnp.asarray(m1), jnp.asarray(m2)))
        return estimates, final
