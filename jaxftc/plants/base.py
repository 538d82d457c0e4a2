"""The plant interface: what the closed loop, the NLGA design, the LQR and the tools need of a
mechanical system, and nothing else.

A plant is input-affine with the friction force ``F`` entering where the input ``u`` does and a
disturbance ``d`` through its own field::

    dx/dt = n(x) + g(x) (u - F) + p_d(x) d,        fault f = -F, so l = g.

A plant is a subclass of :class:`Plant` (one file per plant): a frozen, hashable object, so it
can be the static part of a compiled rollout, whose parameters are a ``NamedTuple`` pytree
(:attr:`Plant.Params`, the leaves that are sampled, perturbed and differentiated). States are
passed as any sequence of ``n_states`` scalars (an ``(n,)`` array or a tuple of scalars: the
rollout keeps its state as a tuple, contiguous under ``vmap``), and vector fields are returned
as tuples of scalars.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import Any, ClassVar

import jax.numpy as jnp
import numpy as np
from jax import Array


@dataclass(frozen=True)
class State:
    """One state variable: its name (a scenario key, e.g. ``initial.<name>``) and unit."""

    name: str
    unit: str
    doc: str = ""


@dataclass(frozen=True)
class Parameter:
    """One physical parameter: its ``[plant]``/``[nominal]`` key, default value, unit, meaning.

    ``default`` is the nominal (controller and filter) value; ``plant_default`` the simulated
    plant's when it differs (the model mismatch of the shipped scenario).
    """

    name: str
    default: float
    unit: str
    doc: str
    plant_default: float | None = None
    nonnegative: bool = False  # allow 0 (a damping); else the value must be > 0


@dataclass(frozen=True)
class Plant(abc.ABC):
    """Base class of a plant (see the module docstring). Subclasses set the class attributes
    and implement the abstract methods; the rest has generic defaults.

    Class attributes:
        name: the ``[plant] kind`` value.
        title: one line for tables and plots.
        states: the state variables, in order.
        parameters: the physical parameters, in the order of :attr:`Params`' fields.
        Params: a ``NamedTuple`` with one field per parameter.
        velocity_index: the state the friction sees (sliding velocity).
        input_unit: unit of ``u`` and of the friction force (``"N"`` or ``"N m"``).
        output_name, output_unit: the tracked output (what the reference is for).
        excursion_name, excursion_unit: the quantity whose peak the metrics report.
        divergence_limits: ``|x_j|`` past which a Monte Carlo run is declared diverged
            (``inf`` = no limit), one per state.
        excursion_bound: a bound the excursion should stay under (default none).
    """

    name: ClassVar[str]
    title: ClassVar[str]
    states: ClassVar[tuple[State, ...]]
    parameters: ClassVar[tuple[Parameter, ...]]
    Params: ClassVar[type]
    velocity_index: ClassVar[int]
    input_unit: ClassVar[str]
    output_name: ClassVar[str]
    output_unit: ClassVar[str]
    excursion_name: ClassVar[str]
    excursion_unit: ClassVar[str]
    divergence_limits: ClassVar[tuple[float, ...]]
    excursion_bound: ClassVar[float] = math.inf
    """A bound the excursion stays under in a healthy run (``jaxftc reproduce`` checks it)."""

    # -- dynamics ----------------------------------------------------------------------------
    @abc.abstractmethod
    def drift(self, x, p) -> tuple:
        """``n(x)``: the frictionless, unforced vector field."""

    @abc.abstractmethod
    def input_field(self, x, p) -> tuple:
        """``g(x)``: where the input (and the friction, ``l = g``) enters."""

    @abc.abstractmethod
    def disturbance_field(self, x, p) -> tuple:
        """``p_d(x)``: where the disturbance ``d`` enters (zeros when there is none)."""

    def vector_field(self, x, u: Array, friction: Array, d: Array, p) -> tuple:
        """``n + g (u - friction) + p_d d`` as a tuple of scalars (override for a fused form)."""
        net = u - friction
        return tuple(
            a + b * net + c * d
            for a, b, c in zip(
                self.drift(x, p),
                self.input_field(x, p),
                self.disturbance_field(x, p),
                strict=True,
            )
        )

    # -- the NLGA design ---------------------------------------------------------------------
    @abc.abstractmethod
    def decoupled_output(self, x, p) -> Array:
        """The candidate output ``xbar(x)`` with ``L_{p_d} xbar = 0`` (paper Eq. 13)."""

    output_rates: ClassVar[Any] = None
    """Optional closed form of the decoupled output's ``(M1, M2)``: a method
    ``output_rates(x, u, p) -> (M1(x), M2(x, u))`` (paper Eq. 14-15), or ``None`` (default):
    the rollout then derives them by forward-mode autodiff of :meth:`decoupled_output` along
    the fields, every sample. A plant whose Lie derivatives simplify (the cart-pole's are
    ``1/(M+m)`` and ``u/(M+m)``) saves the rollout that work; :func:`jaxftc.nlga.design` checks
    the closed form against the autodiff ones on :meth:`sample_states` and refuses a plant
    whose two disagree."""

    def sample_states(self) -> np.ndarray:
        """States on which the design conditions are checked, shape ``(k, n_states)``.

        Default: 64 states uniform over ``+-`` :meth:`state_scale`."""
        rng = np.random.default_rng(0)
        return rng.uniform(-1, 1, (64, self.n_states)) * np.asarray(self.state_scale())

    def state_scale(self) -> tuple[float, ...]:
        """A typical magnitude per state (design-check samples); default 1 each."""
        return (1.0,) * self.n_states

    # -- control -----------------------------------------------------------------------------
    @abc.abstractmethod
    def tracked_output(self, x) -> Array:
        """The output the reference ``r`` is for (the tracking error is this minus ``r``)."""

    @abc.abstractmethod
    def reference_state(self, r: Array, r_dot: Array) -> tuple:
        """The state the controller regulates to for reference ``r`` moving at ``r_dot``
        (``r_dot = 0`` without velocity feedforward)."""

    def equilibrium(self, p) -> tuple[np.ndarray, float]:
        """``(x0, u0)`` of the LQR linearisation (friction and disturbance left out);
        default the origin at rest with no input."""
        return np.zeros(self.n_states), 0.0

    def excursion(self, x) -> Array:
        """The scalar whose peak the metrics report (``max_abs_excursion``); default the
        tracked output."""
        return self.tracked_output(x)

    # -- scenario ----------------------------------------------------------------------------
    def scenario_defaults(self) -> dict[str, dict[str, Any]]:
        """This plant's default values of the generic scenario sections (``{section: {key:
        value}}``): what ``jaxftc scenario --plant NAME`` prints beyond the parameters."""
        return {}

    def default_distribution(self) -> dict[str, dict[str, Any]]:
        """The Monte Carlo distribution of this plant (``{parameter: entry}``, the
        ``[montecarlo]`` table format of :mod:`jaxftc.distribution`), in its parameter order."""
        return {}

    # -- derived -----------------------------------------------------------------------------
    @property
    def n_states(self) -> int:
        return len(self.states)

    @property
    def state_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.states)

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return tuple(q.name for q in self.parameters)

    def params(self, values, dtype=None):
        """:attr:`Params` from a mapping (or any object with the parameter attributes)."""
        get = values.get if isinstance(values, dict) else (lambda k: getattr(values, k))
        return self.Params(*(jnp.asarray(np.float64(get(k)), dtype) for k in self.parameter_names))


def uniform(low: float, high: float, relative: bool = True) -> dict:
    """A ``uniform`` entry of a distribution table (:meth:`Plant.default_distribution`)."""
    entry = {"family": "uniform", "low": low, "high": high}
    return entry if relative else {**entry, "relative": False}


def stack(fields) -> Array:
    """A plant's fields (a tuple of ``n`` scalars or arrays of one shape, as
    :meth:`Plant.input_field` returns them) as one array of shape ``(n, *shape)``, the fields
    broadcast together."""
    return jnp.stack(jnp.broadcast_arrays(*fields))
