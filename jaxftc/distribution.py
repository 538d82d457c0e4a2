"""Scenario distributions: which leaves of a built closed loop are random, and how, for any plant.

A :class:`Distribution` is a frozen, validated description (parsed from the ``[montecarlo]``
table of a scenario TOML); :func:`sample` ``(dist, loop, key)`` is a pure, jittable and
vmappable function that returns a perturbed copy of a built :class:`~jaxftc.ClosedLoop` and the
values it drew. Nothing is recompiled between draws: only leaves change.

Parameters are named by what they perturb (:func:`parameters` lists a plant's):

======================  ==================================  =====================================
name                    reference value (``relative``)      perturbs
======================  ==================================  =====================================
``plant.<key>``         the nominal model's ``<key>``       the simulated plant's ``<key>``
``nominal.<key>``       the nominal model's ``<key>``       the model of the filter and of the
                                                            LQR design (gain redesigned per run)
``friction_scale``      1 (a common factor)                 plant ``Fc``, ``Fs``, ``Fv`` together
``friction.<key>``      the scenario's value                the plant's friction (``coulomb``,
                                                            ``static``, ``viscous``,
                                                            ``stribeck_velocity``, ``offset``)
``noise_std``           scenario noise std (every state)    ``noise_std`` (relative only)
``disturbance_std``     scenario disturbance std            ``disturbance_std``
``initial.<state>``     (absolute only), state unit         that state's initial value
======================  ==================================  =====================================

TOML format (one entry per parameter; a parameter left out keeps the plant's default), here for
the two-mass drive::

    [montecarlo]
    "plant.motor_inertia" = { family = "uniform", low = 0.9, high = 1.1 }   # x nominal J_m
    "friction.coulomb" = { family = "lognormal", median = 1.2, sigma = 0.3 }
    "initial.load_angle" = { family = "truncated", mean = 0, std = 0.03, low = -0.05, high = 0.05 }

    [montecarlo.plant]            # the same, as a sub-table
    shaft_stiffness = 1.05        # a bare number: fixed, in the parameter's default mode

and on the command line ``--set 'montecarlo.plant.load_inertia={family="normal", mean=1,
std=0.02}'`` (the value is TOML) or ``--set montecarlo.friction.coulomb=2``.

Families and their keys:

- ``fixed``: ``value``.
- ``uniform``: ``low < high`` (``low == high`` is allowed and is a fixed value).
- ``normal``: ``mean``, ``std >= 0``; only for parameters that may take any sign.
- ``lognormal``: ``median > 0``, ``sigma >= 0`` (std of the logarithm): ``median exp(sigma z)``.
- ``truncated``: normal ``mean``, ``std > 0`` truncated to ``[low, high]``.
- ``scenario``: keep the value of the built loop (not sampled).

Every entry may set ``relative = true`` (the draw multiplies the parameter's *reference value*)
or ``false`` (the draw is the value itself, in SI units); the default is the parameter's
default mode. A distribution whose support leaves the physical range of its parameter (a
negative mass, a negative std) is refused.

Mismatch is plant-only unless ``nominal.*`` entries are drawn: then the filter and the LQR gain
(redesigned in JAX for each run, :meth:`~jaxftc.ClosedLoop.redesign`) use the drawn model.
Friction ageing changes the plant's friction only: ``params.model_compensator`` keeps the
coefficients it was built with (a stale model, as in practice). Each plant has a default
distribution (:meth:`jaxftc.plants.Plant.default_distribution`, listed in the README); every
other parameter keeps the scenario's value.

Each parameter draws from its own key, ``fold_in(key, j)`` with ``j`` its position in
:func:`parameters` (the plant's default entries first, in its order, then the others):
changing the distribution of one parameter does not change the draws of the others.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
from jax import Array

from . import names as _names
from . import plants as _plants
from .fields import number
from .fields import spec as _field
from .rollout import ClosedLoop
from .scenario import DEFAULT_PLANT, ScenarioError

_FINITE = _field(None, float).metadata  # any finite number (the family checks the rest)

FAMILIES = ("fixed", "uniform", "normal", "lognormal", "truncated", "scenario")

_FAMILY_KEYS = {
    "fixed": ("value",),
    "uniform": ("low", "high"),
    "normal": ("mean", "std"),
    "lognormal": ("median", "sigma"),
    "truncated": ("mean", "std", "low", "high"),
    "scenario": (),
}

NAMESPACES = ("plant", "nominal", "friction", "initial")
"""Prefixes of parameter names, also accepted as sub-tables (``[montecarlo.plant]``)."""

FRICTION_SCALED = ("friction.coulomb", "friction.static", "friction.viscous")
"""The plant friction coefficients that ``friction_scale`` multiplies (friction ageing)."""


@dataclass(frozen=True)
class ParameterInfo:
    """What a sampled parameter is: its physical range and how a draw is applied."""

    doc: str
    unit: str
    support: str  # "positive", "nonnegative" or "real"
    modes: tuple[str, ...]  # allowed of ("relative", "absolute")
    default_relative: bool


_BOTH = ("relative", "absolute")
_FRICTION = {
    "coulomb": ParameterInfo("plant Coulomb friction Fc", "N", "nonnegative", _BOTH, True),
    "static": ParameterInfo("plant breakaway friction Fs", "N", "nonnegative", _BOTH, True),
    "viscous": ParameterInfo("plant viscous friction Fv", "N s/m", "nonnegative", _BOTH, True),
    "stribeck_velocity": ParameterInfo(
        "plant Stribeck velocity vs", "m/s", "positive", _BOTH, True
    ),
    "offset": ParameterInfo("plant friction offset force", "N", "real", _BOTH, True),
}


def parameters(plant: str | _plants.Plant = DEFAULT_PLANT) -> dict[str, ParameterInfo]:
    """Every parameter a distribution over ``plant`` can address, in draw-key order."""
    plant = _plants.get(plant)
    out: dict[str, ParameterInfo] = {}
    for q in plant.parameters:
        support = "nonnegative" if q.nonnegative else "positive"
        out[f"plant.{q.name}"] = ParameterInfo(f"plant {q.doc}", q.unit, support, _BOTH, True)
    nominal = {}
    for q in plant.parameters:
        support = "nonnegative" if q.nonnegative else "positive"
        nominal[f"nominal.{q.name}"] = ParameterInfo(
            f"nominal model {q.doc} (filter and LQR design)", q.unit, support, _BOTH, True
        )
    out["friction_scale"] = ParameterInfo(
        "common factor on the plant's Fc, Fs, Fv", "1", "nonnegative", ("relative",), True
    )
    out.update({f"friction.{k}": v for k, v in _FRICTION.items()})
    out["noise_std"] = ParameterInfo(
        "measurement noise std (all states)", "1", "nonnegative", ("relative",), True
    )
    out["disturbance_std"] = ParameterInfo("disturbance std", "", "nonnegative", _BOTH, True)
    for st in plant.states:
        out[f"initial.{st.name}"] = ParameterInfo(
            f"initial {st.name}", st.unit, "real", ("absolute",), False
        )
    # nominal.* last: adding them kept every earlier parameter's draw key.
    first = [k for k in plant.default_distribution() if k in out or k in nominal]
    rest = [k for k in out if k not in first] + [k for k in nominal if k not in first]
    every = {**out, **nominal}
    return {k: every[k] for k in first + rest}


@dataclass(frozen=True)
class ParameterDistribution:
    """The distribution of one parameter (validated by :meth:`from_value`).

    Attributes:
        family: one of :data:`FAMILIES`.
        relative: the draw multiplies the reference value (else it is the value, SI units).
        value, low, high, mean, std, median, sigma: the family's numbers (others ``None``).
    """

    family: str
    relative: bool
    value: float | None = None
    low: float | None = None
    high: float | None = None
    mean: float | None = None
    std: float | None = None
    median: float | None = None
    sigma: float | None = None

    @classmethod
    def from_value(
        cls, name: str, spec: Any, field: str | None = None, plant=DEFAULT_PLANT
    ) -> ParameterDistribution:
        """Parse and validate one entry (a table, or a bare number meaning ``fixed``).

        Raises:
            ScenarioError: naming ``field`` (default ``montecarlo.<name>``), the bad value and
                the rule.
        """
        field = field or f"montecarlo.{name}"
        known = parameters(plant)
        if name not in known:
            raise ScenarioError(
                f"{field}: unknown parameter {name!r} (allowed: {', '.join(known)})"
            )
        info = known[name]
        if _is_number(spec):
            spec = {"family": "fixed", "value": spec}
        if not isinstance(spec, Mapping):
            raise ScenarioError(
                f"{field} = {spec!r}: must be a number or a table "
                '{family = "...", ...} (families: ' + ", ".join(FAMILIES) + ")"
            )
        spec = dict(spec)
        family = spec.pop("family", None)
        if family not in FAMILIES:
            raise ScenarioError(
                f"{field}.family = {family!r}: must be one of {', '.join(FAMILIES)}"
            )
        relative = spec.pop("relative", info.default_relative)
        if not isinstance(relative, bool):
            raise ScenarioError(f"{field}.relative = {relative!r}: must be true or false")
        mode = "relative" if relative else "absolute"
        if family != "scenario" and mode not in info.modes:
            raise ScenarioError(
                f"{field}.relative = {str(relative).lower()}: {name} is {info.modes[0]} only"
            )
        allowed = _FAMILY_KEYS[family]
        for key in spec:
            if key not in allowed:
                raise ScenarioError(
                    f"{field}.{key}: unknown key for family {family!r} "
                    f"(allowed: family, relative{''.join(', ' + k for k in allowed)})"
                )
        numbers = {}
        for key in allowed:
            if key not in spec:
                raise ScenarioError(f"{field}.{key}: missing (family {family!r} needs it)")
            numbers[key] = number(f"{field}.{key}", spec[key], _FINITE)
        dist = cls(family, relative, **numbers)
        dist._check(name, field, info.support)
        return dist

    def _check(self, name: str, field: str, support: str) -> None:
        bound = {"positive": "> 0", "nonnegative": ">= 0", "real": "finite"}[support]

        def ok(x: float) -> bool:
            return x > 0 if support == "positive" else (x >= 0 if support == "nonnegative" else 1)

        f = self.family
        if f in ("uniform", "truncated") and not self.low <= self.high:
            raise ScenarioError(
                f"{field}.low = {self.low!r}: must be <= {field}.high = {self.high!r}"
            )
        if f in ("normal", "truncated") and not self.std >= 0:
            raise ScenarioError(f"{field}.std = {self.std!r}: must be >= 0")
        if f == "truncated" and not self.std > 0:
            raise ScenarioError(f"{field}.std = {self.std!r}: must be > 0 for a truncated normal")
        if f == "lognormal":
            if not self.sigma >= 0:
                raise ScenarioError(f"{field}.sigma = {self.sigma!r}: must be >= 0")
            if not self.median > 0:
                raise ScenarioError(f"{field}.median = {self.median!r}: must be > 0")
        if f == "fixed" and not ok(self.value):
            raise ScenarioError(f"{field}.value = {self.value!r}: {name} must be {bound}")
        if f in ("uniform", "truncated") and not ok(self.low):
            raise ScenarioError(
                f"{field}.low = {self.low!r}: {name} must be {bound} (its support must be too)"
            )
        if f == "normal" and support != "real" and self.std > 0:
            raise ScenarioError(
                f"{field}.family = 'normal': {name} must be {bound}; use truncated or lognormal"
            )
        if f == "normal" and support != "real" and not ok(self.mean):
            raise ScenarioError(f"{field}.mean = {self.mean!r}: {name} must be {bound}")

    def to_dict(self) -> dict[str, Any]:
        """The entry as a TOML/JSON-ready table that :meth:`from_value` reads back."""
        out: dict[str, Any] = {"family": self.family}
        if self.family != "scenario":
            out["relative"] = self.relative
        for key in _FAMILY_KEYS[self.family]:
            out[key] = getattr(self, key)
        return out

    def draw(self, key: Array, dtype) -> Array:
        """One draw (a scalar of ``dtype``); the factor when ``relative``, else the value."""
        f = self.family

        def c(v):
            return jnp.asarray(v, dtype)

        if f == "fixed":
            return c(self.value)
        if f == "uniform":
            return jax.random.uniform(key, (), dtype, c(self.low), c(self.high))
        if f == "normal":
            return c(self.mean) + c(self.std) * jax.random.normal(key, (), dtype)
        if f == "lognormal":
            return c(self.median) * jnp.exp(c(self.sigma) * jax.random.normal(key, (), dtype))
        if f == "truncated":
            lo = (self.low - self.mean) / self.std
            hi = (self.high - self.mean) / self.std
            z = jax.random.truncated_normal(key, c(lo), c(hi), (), dtype)
            return jnp.clip(c(self.mean) + c(self.std) * z, c(self.low), c(self.high))
        raise ValueError(f"family {f!r} has no draw")  # "scenario" is handled by sample()


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def flatten(table: Mapping[str, Any] | None) -> dict[str, Any]:
    """A ``[montecarlo]`` table with its sub-tables (``[montecarlo.plant]``) as dotted names."""
    out: dict[str, Any] = {}
    for key, value in (table or {}).items():
        if key in NAMESPACES and isinstance(value, Mapping) and "family" not in value:
            for sub, entry in value.items():
                out[f"{key}.{sub}"] = entry
        else:
            out[key] = value
    return out


@dataclass(frozen=True)
class Distribution:
    """A validated scenario distribution over one plant: one :class:`ParameterDistribution` per
    parameter of :func:`parameters`.

    Frozen and hashable, so it can be a static argument of ``jax.jit``. Build it with
    :meth:`from_table`; ``Distribution()`` is the cart-pole's default.
    """

    parameters: tuple[tuple[str, ParameterDistribution], ...] = ()
    plant: str = DEFAULT_PLANT

    def __post_init__(self):
        if not self.parameters:
            default = Distribution.from_table(plant=self.plant).parameters
            object.__setattr__(self, "parameters", default)

    @classmethod
    def from_table(
        cls,
        table: Mapping[str, Any] | None = None,
        ignore=(),
        prefix="montecarlo",
        plant: str | _plants.Plant = DEFAULT_PLANT,
    ) -> Distribution:
        """Validated distribution from a ``[montecarlo]``-style table.

        Args:
            table: maps parameter names to entries (tables or bare numbers; sub-tables
                ``plant``, ``friction``, ``initial`` are read as dotted names); missing
                parameters keep the plant's default distribution.
            ignore: keys of the table that are not parameters (a tool's own settings, such
                as ``runs``); every other unknown key is an error.
            prefix: table name used in error messages.
            plant: the plant the distribution is over (a name or a Plant).

        Raises:
            ScenarioError: one line naming the field, the value and the rule.
        """
        model = _plants.get(plant)
        known = parameters(model)
        defaults = model.default_distribution()
        entries = {
            n: ParameterDistribution.from_value(
                n, defaults.get(n, {"family": "scenario"}), f"{model.name} default {n}", model
            )
            for n in known
        }
        skip = set(ignore)
        for name, spec in flatten(table).items():
            if name in skip:
                continue
            if name not in known:
                raise ScenarioError(
                    f"{prefix}.{name}: unknown parameter (allowed for plant {model.name}: "
                    f"{', '.join(known)}"
                    + (f"; settings: {', '.join(sorted(skip))}" if skip else "")
                    + ")"
                )
            entries[name] = ParameterDistribution.from_value(name, spec, f"{prefix}.{name}", model)
        return cls(tuple((n, entries[n]) for n in known), model.name)

    def __getitem__(self, name: str) -> ParameterDistribution:
        return dict(self.parameters)[name]

    @property
    def sampled(self) -> tuple[str, ...]:
        """Names of the parameters that are drawn (not ``fixed`` and not ``scenario``)."""
        return tuple(n for n, d in self.parameters if d.family not in ("fixed", "scenario"))

    def replace(self, **entries: Any) -> Distribution:
        """Copy with some entries replaced (tables, numbers or ParameterDistribution); names
        with dots are passed as ``**{"plant.mass": ...}``."""
        table = {
            n: (d.to_dict() if isinstance(d, ParameterDistribution) else d)
            for n, d in entries.items()
        }
        current = {n: d.to_dict() for n, d in self.parameters}
        return Distribution.from_table({**current, **table}, plant=self.plant)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Plain nested dict (TOML/JSON-ready; :meth:`from_table` reads it back)."""
        return {n: d.to_dict() for n, d in self.parameters}


def draw(dist: Distribution, key: Array, dtype=jnp.float32) -> dict[str, Array]:
    """The draws of every parameter that is not ``scenario`` (factors for relative entries).

    Args:
        dist: the distribution.
        key: PRNG key; parameter ``j`` of :func:`parameters` uses ``fold_in(key, j)``.
        dtype: floating dtype of the draws (drawn in float32, then cast).

    Returns:
        ``{name: scalar}`` in :func:`parameters` order.
    """
    out = {}
    for j, (name, d) in enumerate(dist.parameters):
        if d.family != "scenario":
            # Drawn in float32 whatever the dtype (as the rollout's noise), so float32 and
            # float64 runs of one key are the same scenario.
            out[name] = d.draw(jax.random.fold_in(key, j), jnp.float32).astype(dtype)
    return out


def sample(dist: Distribution, loop: ClosedLoop, key: Array) -> tuple[ClosedLoop, dict[str, Array]]:
    """Draw one scenario from ``dist`` around a built loop.

    Pure: jit it with ``dist`` static (or closed over) and ``vmap`` over ``key``
    (``in_axes=(None, 0)`` for ``(loop, key)``).

    Args:
        dist: the distribution.
        loop: a built closed loop (:func:`jaxftc.build`), unbatched.
        key: PRNG key of this draw (independent of the noise key of the rollout).

    Returns:
        ``(perturbed_loop, draws)``: the loop with the plant, plant friction, noise and
        disturbance levels and initial state replaced (nominal model, gain, filter and
        model-based compensator untouched), and :func:`draw`'s dict.
    """
    p = loop.params
    dtype = p.sample_time.dtype
    draws = draw(dist, key, dtype)
    table = _names.table(loop.config.plant)
    states = loop.config.plant.state_names
    new = p
    for name, drawn in draws.items():
        if name in ("friction_scale", "noise_std"):
            continue
        entry = table[_table_key(name, states)]
        if dist[name].relative:
            # A plant parameter is drawn around the nominal model's value (module docstring).
            ref = ("nominal", *entry.path[1:]) if entry.path[0] == "plant" else entry.path
            drawn = drawn * _names.read(p, ref)
        new = _names.write(new, entry.path, drawn)
    if "friction_scale" in draws:  # friction ageing: Fc, Fs, Fv by one common factor
        common = draws["friction_scale"]
        for name in FRICTION_SCALED:
            path = table[name].path
            new = _names.write(new, path, common * _names.read(new, path))
    if "noise_std" in draws:
        new = new._replace(noise_std=p.noise_std * draws["noise_std"])
    if "friction.offset" in draws:
        loop = loop.with_config(friction_offset=True)
    new = ClosedLoop(loop.config, new)
    if any(name.startswith("nominal.") for name in draws):
        new = new.redesign()  # the controller designed on the drawn model, as the filter
    return new, draws


def _table_key(name: str, states) -> str:
    """The name-table key (:mod:`jaxftc.names`) of distribution parameter ``name``."""
    if name == "disturbance_std":
        return "disturbance.std"
    if name.startswith("initial."):
        return f"initial.state[{states.index(name.split('.', 1)[1])}]"
    return name


def friction_scale(dist: Distribution, draws: Mapping[str, Any]) -> Any:
    """The friction ageing factor of a draw: the geometric mean of the factors on ``Fc``,
    ``Fs``, ``Fv`` (each times ``friction_scale``). Works on NumPy or JAX arrays of draws.

    Raises:
        ScenarioError: when one of the three is drawn in absolute terms (no factor exists).
    """
    common = draws.get("friction_scale", 1.0)
    factors = []
    for name in FRICTION_SCALED:
        d = dist[name]
        if d.family == "scenario":
            factors.append(1.0)
        elif not d.relative:
            raise ScenarioError(
                f"montecarlo.{name}.relative = false: the friction scale needs relative entries"
            )
        else:
            factors.append(draws[name])
    return common * (factors[0] * factors[1] * factors[2]) ** (1.0 / 3.0)


__all__ = [
    "FAMILIES",
    "Distribution",
    "ParameterDistribution",
    "ParameterInfo",
    "draw",
    "flatten",
    "friction_scale",
    "parameters",
    "sample",
]
