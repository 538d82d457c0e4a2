"""Tunable parameters: scenario names mapped to :class:`~jaxftc.ClosedLoop` leaves.

A tuned parameter is named as in the scenario (``filter.forgetting_factor``; the paper's symbols
``filter.beta`` and ``filter.lam`` are accepted as aliases) and is optimised in log space,
``z = log(value)``, inside a box ``[log low, log high]``: positivity is built in and the
optimiser's steps are relative changes, which suits gains that span decades.

The mapping is explicit (:data:`TUNABLE`, plus ``plant.<key>`` for every parameter of the
scenario's plant: :func:`tunable`): a name writes every leaf that :func:`jaxftc.build`
derives from that scenario field, so ``apply(build(s), {name: v})`` has the same leaves as
``build(s.with_overrides({name: v}))``. Where the scenario leaves a model-based compensator
value to "follow" a filter or plant value (``compensator.model_bandwidth`` unset follows
``filter.bandwidth``, ``model_coulomb``/``model_viscous`` unset follow the plant's friction),
the tuned value is written there too, exactly as ``build`` would.

The controller is tunable too, co-designed with the filter: ``controller.input_weight`` (``R``),
``controller.state_weight`` (all of ``Q``'s diagonal, one log-parameter per entry) or one entry
``controller.state_weight[j]``, and the nominal model ``nominal.<key>``; the LQR gain then follows
them inside JAX (:meth:`jaxftc.ClosedLoop.redesign`, implicit differentiation of the Riccati
equation). The rival estimators' gains are ``<estimator>.<gain>`` (``eso.observer_bandwidth``);
a gain derived at build (``None`` in the scenario) starts from its derived value, and tuning
another parameter does not re-derive it (it is resolved once, by ``jaxftc.build``). Refused,
with the reason: ``controller.*`` when the scenario gives an explicit
``controller.gain`` (no LQR to redesign), ``friction.smoothing`` (the surrogate itself: set
``tuning.smoothing``), and anything that is not a positive float.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from jax import Array

from jaxftc import ClosedLoop, Scenario, ScenarioError, estimators
from jaxftc import names as name_table

ALIASES = {
    "filter.beta": "filter.forgetting_factor",
    "filter.lam": "filter.bandwidth",
    "filter.lambda": "filter.bandwidth",
}
"""The paper's symbols for the two filter gains (paper Eq. 11-12)."""

_NOT_TUNED = ("controller.max_input", "compensator.switch_on")
_LOOP_SECTIONS = ("plant", "nominal", "friction", "controller")


def tunable(scenario: Scenario | None = None) -> dict[str, name_table.Name]:
    """Every tunable name for ``scenario``'s plant (default the cart-pole), with its entry of
    the name table (:mod:`jaxftc.names`: the leaf it writes and the follow rule): ``plant.<key>``
    and ``nominal.<key>`` for every parameter, the plant friction's coefficients, the
    estimators' gains (``filter.*``, ``compensator.model_*``, ``<estimator>.<gain>``: every
    registered estimator's), ``controller.input_weight`` and ``controller.state_weight[j]``
    for every state. Offsets (any sign) and the friction's sign smoothing are not."""
    scenario = scenario or Scenario()
    sections = (*_LOOP_SECTIONS, *(estimators.get(k).scenario_section for k in estimators.kinds()))
    out = {}
    for key, entry in name_table.table(scenario.plant_model).items():
        if (
            ":" in key
            or entry.path is None
            or entry.support == "real"
            or key in _NOT_TUNED
            or key in _REFUSED
            or entry.section not in sections
        ):
            continue
        out[key] = entry
    rank = ["filter", "friction", "compensator", *estimators.names(), "plant", "nominal"]
    return dict(sorted(out.items(), key=lambda kv: _rank(rank, kv[1].section)))


FRICTION_USES = {
    "none": (),
    "coulomb_viscous": ("coulomb", "viscous"),
    "stribeck": ("coulomb", "static", "viscous", "stribeck_velocity"),
    "lugre": (
        "coulomb",
        "static",
        "viscous",
        "stribeck_velocity",
        "lugre_stiffness",
        "lugre_damping",
    ),
}
"""The friction coefficients each model reads (:mod:`jaxftc.friction`)."""


def identifiable(scenario: Scenario) -> dict[str, name_table.Name]:
    """The names a recorded run can inform (:mod:`identification`): the plant's parameters,
    the coefficients its friction model reads, the friction offset and the initial state;
    entries of the name table, as :func:`tunable` gives them."""
    uses = FRICTION_USES[scenario.friction.model]
    out = {}
    for key, entry in name_table.table(scenario.plant_model).items():
        section, _, field = key.partition(".")
        if (
            section == "plant"
            or (section == "friction" and field in uses)
            or key == "friction.offset"
            or key.startswith("initial.state[")
        ):
            out[key] = entry
    return out


def _not_identifiable(name: str, scenario: Scenario) -> str | None:
    """Why the record cannot inform table name ``name`` (``None``: it is not in the table)."""
    section, _, field = name.partition(".")
    if name == "friction.smoothing":
        return "is the fit's friction surrogate itself (set identify.smoothing)"
    if section == "friction":
        return (
            f"is not read by friction.model = {scenario.friction.model!r} (it reads "
            f"{', '.join(FRICTION_USES[scenario.friction.model]) or 'nothing'})"
        )
    if section == "nominal":
        return "sets the model of the estimators and the LQR design, not the recorded plant"
    if section in ("controller", "simulation", "metrics", "reference", "noise", "disturbance"):
        return "belongs to the loop the record ran in, not to the plant (set it as a value)"
    if section == "compensator" or ":" in name or section in estimators.own_sections():
        return "is an estimator's gain: the recorded loop runs no estimator"
    if section == "filter":
        return "is an estimator's gain: the recorded loop runs no estimator"
    return None


def _rank(order: list, section: str) -> int:
    return order.index(section) if section in order else len(order)


def __getattr__(name: str):
    if name == "TUNABLE":  # the names that are neither the plant's own nor a channel estimator's
        per_plant = ("plant.", "nominal.", "controller.")
        own = estimators.names()
        return {
            k: v
            for k, v in tunable().items()
            if not k.startswith(per_plant) and k.split(".")[0] not in own
        }
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def expand(names: Sequence[str], scenario: Scenario | None = None) -> list[str]:
    """``controller.state_weight`` -> one name per entry ``controller.state_weight[j]``."""
    n = (scenario or Scenario()).plant_model.n_states
    out = []
    for name in names:
        if isinstance(name, str) and name.strip() == "controller.state_weight":
            out += [f"controller.state_weight[{j}]" for j in range(n)]
        else:
            out.append(name)
    return out


_REFUSED = {
    "friction.smoothing": "is the friction surrogate itself; set tuning.smoothing instead",
}

# The distribution's (jaxftc.distribution) entries that overwrite a tunable leaf: a plant
# parameter the distribution draws (around the nominal model) would have no effect on the runs;
# a friction coefficient only when drawn in absolute terms.
_DRAWN_IF_ABSOLUTE = ("friction.coulomb", "friction.static", "friction.viscous")
_DRAWN_IF_ABSOLUTE += ("friction.stribeck_velocity",)


def canonical(
    name: str,
    field: str = "tuning.params",
    scenario: Scenario | None = None,
    identify: bool = False,
) -> str:
    """The scenario name of a parameter (resolving aliases); ``plant.<key>`` names are checked
    against ``scenario``'s plant (default the cart-pole). ``identify``: the names a record can
    inform (:func:`identifiable`) instead of the tunable ones.

    Raises:
        ScenarioError: for a name that is not tunable (identifiable), with the reason or the
            allowed names.
    """
    if not isinstance(name, str):
        raise ScenarioError(f"{field}: parameter names must be strings, got {name!r}")
    name = ALIASES.get(name.strip(), name.strip())
    scenario = scenario or Scenario()
    if identify:
        allowed_names = identifiable(scenario)
        if name in allowed_names:
            return name
        if name in name_table.table(scenario.plant_model):
            reason = _not_identifiable(name, scenario)
            raise ScenarioError(f"{field}: parameter {name!r} cannot be identified: it {reason}")
        raise ScenarioError(
            f"{field}: unknown parameter {name!r} (allowed: {', '.join(allowed_names)})"
        )
    allowed_names = tunable(scenario)
    if name in allowed_names:
        if name.startswith("controller.") and scenario.controller.gain is not None:
            raise ScenarioError(
                f"{field}: parameter {name!r} cannot be tuned: controller.gain is set (an "
                "explicit gain, no LQR design to redesign)"
            )
        return name
    section = name.split(".", 1)[0]
    reason = _REFUSED.get(name) or _REFUSED.get(section)
    if reason is not None:
        raise ScenarioError(f"{field}: parameter {name!r} cannot be tuned: it {reason}")
    allowed = ", ".join(list(allowed_names) + list(ALIASES))
    raise ScenarioError(f"{field}: unknown parameter {name!r} (allowed: {allowed})")


def scenario_value(scenario: Scenario, name: str) -> float:
    """The value of tunable ``name`` in ``scenario``, resolving "follow" defaults as build does
    (:func:`jaxftc.names.value`)."""
    return name_table.value(scenario, name)


@dataclass(frozen=True)
class Parameter:
    """One tuned parameter.

    Attributes:
        name: scenario name (``section.key``).
        initial: starting value (the scenario's, projected into the bounds), SI units.
        low, high: bounds, ``0 < low < high``, SI units.
        targets: the paths of the loop leaves it writes (:mod:`jaxftc.names`): its own and
            those that follow it in the scenario.
        redesign: the LQR gain depends on it.
        log: optimised in log space (a positive parameter); otherwise in its own units (an
            offset or an initial state, of any sign: identification only).
    """

    name: str
    initial: float
    low: float
    high: float
    targets: tuple[tuple, ...]
    redesign: bool = False
    log: bool = True

    @property
    def label(self) -> str:
        """Short label for progress lines and plots (``beta``, ``lambda`` for the filter gains)."""
        return {"filter.forgetting_factor": "beta", "filter.bandwidth": "lambda"}.get(
            self.name, self.name
        )


@dataclass(frozen=True)
class ParameterSet:
    """The tuned parameters, in order (static and hashable: a ``jax.jit`` static argument)."""

    parameters: tuple[Parameter, ...]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)

    @property
    def labels(self) -> tuple[str, ...]:
        return tuple(p.label for p in self.parameters)

    @property
    def initial(self) -> np.ndarray:
        """Starting values, ``(n,)``, SI units."""
        return np.array([p.initial for p in self.parameters])

    @property
    def log_lower(self) -> np.ndarray:
        return np.log([p.low for p in self.parameters])

    @property
    def log_upper(self) -> np.ndarray:
        return np.log([p.high for p in self.parameters])

    def __len__(self) -> int:
        return len(self.parameters)

    def apply(self, loop: ClosedLoop, values: Array) -> ClosedLoop:
        """Copy of ``loop`` with the parameters set (works on traced values).

        Args:
            loop: a built closed loop.
            values: ``(n,)`` parameter values in SI units, in :attr:`names` order.
        """
        params = loop.params
        for i, p in enumerate(self.parameters):
            for path in p.targets:
                params = name_table.write(params, path, values[i])
        new = ClosedLoop(loop.config, params)
        return new.redesign() if self.redesigns else new

    @property
    def redesigns(self) -> bool:
        """Whether a tuned parameter moves the LQR design (controller weights, nominal model)."""
        return any(p.redesign for p in self.parameters)

    def scenario_overrides(self, scenario: Scenario, values) -> dict[str, object]:
        """``{scenario field: value}`` for :meth:`jaxftc.Scenario.with_overrides`, with the
        ``controller.state_weight[j]`` entries written into ``scenario``'s list."""
        out: dict[str, object] = {}
        for name, v in self.as_dict(values).items():
            if name.endswith("]"):
                base, j = name[:-1].split("[")
                section, key = base.split(".")
                current = out.get(base) or list(getattr(getattr(scenario, section), key))
                current[int(j)] = v
                out[base] = current
            else:
                out[name] = v
        return out

    def as_dict(self, values) -> dict[str, float]:
        """``{name: float(value)}``."""
        return {n: float(v) for n, v in zip(self.names, np.asarray(values), strict=True)}


def resolve(
    scenario: Scenario,
    names: Sequence[str],
    bounds: Mapping[str, tuple[float, float]] | None = None,
    bound_factor: float = 10.0,
    distribution=None,
    identify: bool = False,
    field: str = "tuning.params",
) -> ParameterSet:
    """Validated tuned parameters for ``scenario``.

    Args:
        scenario: the scenario being tuned (gives the starting values).
        names: parameter names (aliases allowed); at least one, no duplicates.
        bounds: ``{name: (low, high)}`` for some of ``names``; the others get
            ``[value / bound_factor, value * bound_factor]``.
        bound_factor: ``> 1``, the default half-width of the box in log space.
        distribution: the :class:`jaxftc.distribution.Distribution` the runs are drawn from
            (refuses tuning a plant parameter that the distribution overwrites), or ``None``.
        identify: the names are identified from a record (:func:`identifiable`); a parameter
            of any sign (``friction.offset``, ``initial.state[j]``) is then allowed, in its
            own units, unbounded unless ``bounds`` gives bounds.
        field: the setting the names came from, in messages.

    Raises:
        ScenarioError: unknown or duplicate names, inverted or non-positive bounds, a
            parameter that is zero or infinite in the scenario (no log), a parameter the
            distribution overwrites.
    """
    section = field.split(".")[0]
    if isinstance(names, str) or not names:
        raise ScenarioError(f"{field} = {names!r}: must be a non-empty list of names")
    canon = [
        canonical(n, field, scenario=scenario, identify=identify) for n in expand(names, scenario)
    ]
    table = identifiable(scenario) if identify else tunable(scenario)
    for n in canon:
        if canon.count(n) > 1:
            raise ScenarioError(f"{field} = {list(names)!r}: {n!r} appears twice")
    given = {}
    chosen = "fitted" if identify else "tuned"
    for key, pair in (bounds or {}).items():
        name = canonical(key, f"{section}.bounds.{key}", scenario, identify)
        if name not in canon:
            shown = list(pair) if isinstance(pair, (list, tuple)) else pair
            raise ScenarioError(
                f"{section}.bounds.{key} = {shown!r}: not a {chosen} parameter "
                f"({chosen}: {', '.join(canon)})"
            )
        real = table[name].support == "real"
        given[name] = _check_bounds(f"{section}.bounds.{key}", pair, positive=not real)
    out = []
    for name in canon:
        _check_not_drawn(name, distribution)
        value = scenario_value(scenario, name)
        entry = table[name]
        if entry.support == "real":
            if not math.isfinite(value):
                raise ScenarioError(f"{name} = {value!r}: a fitted parameter must be finite")
            low, high = given.get(name, (-math.inf, math.inf))
            targets = (entry.path, *(f.path for f in name_table.followers(scenario, name, canon)))
            initial = float(np.clip(value, low, high))
            out.append(Parameter(name, initial, low, high, targets, entry.redesign, log=False))
            continue
        if not (math.isfinite(value) and value > 0):
            raise ScenarioError(
                f"{name} = {value!r}: a tuned parameter must be finite and > 0 in the scenario "
                "(it is optimised in log space)"
            )
        low, high = given.get(name, (value / bound_factor, value * bound_factor))
        # A follower that is tuned itself is written by its own entry, not this one.
        targets = (entry.path, *(f.path for f in name_table.followers(scenario, name, canon)))
        out.append(
            Parameter(
                name,
                float(np.clip(value, low, high)),
                float(low),
                float(high),
                targets,
                entry.redesign,
            )
        )
    return ParameterSet(tuple(out))


def _check_bounds(field: str, pair, positive: bool = True) -> tuple[float, float]:
    ok = (
        isinstance(pair, (list, tuple))
        and len(pair) == 2
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in pair)
    )
    if not ok:
        raise ScenarioError(f"{field} = {pair!r}: must be [low, high], two numbers")
    low, high = float(pair[0]), float(pair[1])
    pair = [low, high]
    if not (math.isfinite(low) and math.isfinite(high)):
        raise ScenarioError(f"{field} = {pair!r}: bounds must be finite")
    if positive and not low > 0:
        raise ScenarioError(f"{field} = {pair!r}: low must be > 0 (log-space optimisation)")
    if not low < high:
        raise ScenarioError(f"{field} = {pair!r}: low must be below high (bounds are inverted)")
    return low, high


def _check_not_drawn(name: str, distribution) -> None:
    if distribution is None:
        return
    if name.startswith(("plant.", "nominal.")) and distribution[name].family != "scenario":
        raise ScenarioError(
            f"tuning.params: {name!r} is overwritten by the distribution "
            f"(montecarlo.{name} is drawn for every run); tuning it has no "
            f'effect (set montecarlo.{name} = {{family = "scenario"}} to tune it)'
        )
    if name in _DRAWN_IF_ABSOLUTE:
        d = distribution[name]
        if d.family != "scenario" and not d.relative:
            raise ScenarioError(
                f"tuning.params: {name!r} is overwritten by the distribution "
                f"(montecarlo.{name} is drawn in absolute terms); tuning it has no effect"
            )
