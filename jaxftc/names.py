"""The name table: scenario keys and the closed-loop leaves they set, with the follow rules.

One entry per scalar a scenario gives the loop: its key ``section.key`` (``section.key[j]``
for entry ``j`` of a per-state list), the path of the :class:`~jaxftc.rollout.LoopParams`
leaf it sets, and how an unset value is resolved — it *follows* another key (the model-based
compensator's Coulomb force follows ``friction.coulomb`` unless set), or it is *derived* at
build from the plant's channel (:meth:`jaxftc.estimators.Estimator.derive`). The follow rules
come from the estimators' gains (:attr:`jaxftc.estimators.Gain.follows`) and the scenario's
own (the metrics window follows the switch-on time and the duration), and are written only
here: :func:`jaxftc.build`, the distributions (:mod:`jaxftc.distribution`), the tuned
parameters (:mod:`tuning.parameters`), the comparison and the identification read them.

A path is a tuple: ``("filter", "bandwidth")`` is ``params.filter.bandwidth``,
``("estimators", "eso", "observer_bandwidth")`` a gain of ``params.estimators["eso"]``,
``("state_weight", 2)`` entry 2 of an array leaf, ``("input_weight",)`` a leaf of
:class:`~jaxftc.rollout.LoopParams` itself.
"""

from __future__ import annotations

import dataclasses
import functools

import jax.numpy as jnp

from . import estimators, plants
from .friction import FrictionParams
from .reference import ReferenceParams


@dataclasses.dataclass(frozen=True)
class Name:
    """One entry of the table.

    Attributes:
        key: the scenario key, ``section.key`` or ``section.key[j]``.
        path: the loop leaf it sets (module docstring); ``None`` for a key that sets no leaf
            (``simulation.duration``).
        follows: the key whose resolved value an unset value takes, or ``None``.
        derived: an unset value is derived at build (an estimator's gain).
        redesign: the LQR gain depends on it (:meth:`jaxftc.ClosedLoop.redesign`).
        support: ``"positive"``, ``"nonnegative"`` or ``"real"``.
    """

    key: str
    path: tuple | None
    follows: str | None = None
    derived: bool = False
    redesign: bool = False
    support: str = "positive"

    @property
    def section(self) -> str:
        return self.key.split(".", 1)[0]


def _support(nonnegative: bool, real: bool = False) -> str:
    return "real" if real else ("nonnegative" if nonnegative else "positive")


_FRICTION_SUPPORT = {
    "coulomb": "nonnegative",
    "static": "nonnegative",
    "viscous": "nonnegative",
    "stribeck_velocity": "positive",
    "smoothing": "nonnegative",
    "lugre_stiffness": "positive",
    "lugre_damping": "nonnegative",
}


@functools.cache
def _table(plant: plants.Plant, registry: tuple) -> dict[str, Name]:
    out: dict[str, Name] = {}

    def add(name: Name):
        out[name.key] = name

    add(Name("simulation.sample_time", ("sample_time",)))
    add(Name("simulation.duration", None))
    for j in range(plant.n_states):
        add(Name(f"simulation.state_limit[{j}]", ("state_limit", j)))
    for q in plant.parameters:
        add(Name(f"plant.{q.name}", ("plant", q.name), support=_support(q.nonnegative)))
    for q in plant.parameters:
        add(
            Name(
                f"nominal.{q.name}",
                ("nominal", q.name),
                redesign=True,
                support=_support(q.nonnegative),
            )
        )
    for f in FrictionParams._fields:
        add(Name(f"friction.{f}", ("friction", f), support=_FRICTION_SUPPORT[f]))
    add(Name("friction.offset", ("friction_offset",), support="real"))
    for name in registry:
        e = estimators.get(name)
        for g in e.gains:
            path = (e.params_field, g.name) if e.params_field else ("estimators", name, g.name)
            key = gain_key(e, g)
            add(
                Name(
                    key,
                    path,
                    follows=g.follows,
                    derived=g.default is None and g.follows is None,
                    support=_support(g.nonnegative, g.real),
                )
            )
    for j in range(plant.n_states):
        add(Name(f"controller.state_weight[{j}]", ("state_weight", j), redesign=True))
    add(Name("controller.input_weight", ("input_weight",), redesign=True))
    add(Name("controller.max_input", ("max_input",)))
    add(Name("compensator.switch_on", ("switch_on",), support="nonnegative"))
    for f in ReferenceParams._fields:
        add(Name(f"reference.{f}", ("reference", f), support="real"))
    for j in range(plant.n_states):
        add(Name(f"noise.state_std[{j}]", ("noise_std", j), support="nonnegative"))
    add(Name("disturbance.std", ("disturbance_std",), support="nonnegative"))
    for j in range(plant.n_states):
        add(Name(f"initial.state[{j}]", ("initial_state", j), support="real"))
    add(Name("metrics.window_start", ("window_start",), follows="compensator.switch_on"))
    add(Name("metrics.window_stop", ("window_stop",), follows="simulation.duration"))
    return out


def gain_key(estimator, gain) -> str:
    """The table key of an estimator's gain: its scenario key, or ``estimator:gain`` for a gain
    with no key of its own (it always follows another)."""
    return estimator.gain_key(gain.name) if gain.scenario else f"{estimator.name}:{gain.name}"


def _own(scenario, entry: Name):
    """The scenario's own value of ``entry`` (``None``: unset, or no key of its own)."""
    return None if ":" in entry.key else raw(scenario, entry.key)


def table(plant: str | plants.Plant = "cart_pole") -> dict[str, Name]:
    """Every entry for ``plant`` (a name or a :class:`~jaxftc.plants.Plant`), by key.

    A gain that has no scenario key of its own (the model-based compensator's sign smoothing,
    which always follows ``friction.smoothing``) is listed as ``estimator:gain``.
    """
    return _table(plants.get(plant), estimators.kinds())


def raw(scenario, key: str):
    """The value the scenario itself holds for ``key`` (``None``: unset), without resolving."""
    section, name = key.split(".", 1)
    index = None
    if name.endswith("]"):
        name, j = name[:-1].split("[")
        index = int(j)
    value = getattr(getattr(scenario, section), name)
    return value if index is None or value is None else value[index]


def value(scenario, key: str) -> float:
    """The resolved value of ``key`` in ``scenario``: its own, else the value of the key it
    follows, else the value derived at build (:func:`jaxftc.estimators.scenario_gains`).

    Raises:
        KeyError: for a key that is not in the table of the scenario's plant.
    """
    entry = table(scenario.plant_model)[key]
    own = _own(scenario, entry)
    if own is not None:
        return float(own)
    if entry.follows is not None:
        return value(scenario, entry.follows)
    if entry.derived:
        name, gain = entry.path[-2], entry.path[-1]
        return float(estimators.scenario_gains(scenario)[name][gain])
    raise KeyError(f"{key}: unset and neither follows another key nor is derived")


def followers(scenario, key: str, exclude=()) -> tuple[Name, ...]:
    """The entries whose value follows ``key`` in ``scenario`` (unset there, transitively),
    leaving out the keys in ``exclude`` (set by their own entry, e.g. tuned themselves):
    what a change of ``key`` also writes, as :func:`jaxftc.build` would."""
    out = []
    for entry in table(scenario.plant_model).values():
        if entry.follows != key or entry.key in exclude or entry.path is None:
            continue
        if _own(scenario, entry) is None:
            out.append(entry)
            out.extend(followers(scenario, entry.key, exclude))
    return tuple(out)


def read(params, path: tuple):
    """The leaf at ``path`` of a :class:`~jaxftc.rollout.LoopParams`."""
    node = getattr(params, path[0])
    for part in path[1:]:
        node = (
            node[part] if isinstance(part, int) or isinstance(node, dict) else getattr(node, part)
        )
    return node


def write(params, path: tuple, value):
    """A copy of ``params`` with the leaf at ``path`` set to ``value`` (cast to the leaf's
    dtype; works on traced values)."""
    return params._replace(**{path[0]: _write(getattr(params, path[0]), path[1:], value)})


def _write(node, path: tuple, value):
    if not path:
        return jnp.asarray(value, jnp.asarray(node).dtype)
    part, rest = path[0], path[1:]
    if isinstance(part, int):
        leaf = node[part]
        return node.at[part].set(jnp.asarray(value, leaf.dtype))
    if isinstance(node, dict):
        return {**node, part: _write(node[part], rest, value)}
    return node._replace(**{part: _write(getattr(node, part), rest, value)})
