"""Friction estimators: every compensator of the loop, one protocol, one registry.

Selected by ``compensator.kind``. The shipped ones, in registry (and selector) order:

- ``none``: no compensation; ``oracle``: the true friction, an unbuildable reference
  (:mod:`.references`).
- ``nlga``: the paper's NLGA adaptive filter, gains in ``[filter]`` (:mod:`.nlga_filter`).
- ``model``: the model-based Coulomb + viscous compensator, gains ``[compensator] model_*``
  (:mod:`.model`).
- ``eso``: linear extended state observer (Han; Gao 2003), :mod:`.eso`.
- ``dob``: disturbance observer, nominal inverse + first-order Q filter (Ohnishi), :mod:`.dob`.
- ``kalman``: Kalman filter with a random-walk friction state, :mod:`.kalman`.
- ``super_twisting``: Levant's super-twisting sliding-mode observer, :mod:`.super_twisting`.

The channel estimators read the channel ``dy/dt = M1 f + M2`` of the plant's NLGA design (so
they work on every plant); their gains are the scenario section named after them
(``[eso] observer_bandwidth = ...``). See :mod:`jaxftc.estimators.base` for the protocol and
docs/model.md ("Rival estimators") for the equations and the default gains. A user's estimator
is one subclass of :class:`Estimator` passed to :func:`register`: the scenario, the
compensator kinds, ``jaxftc compare``'s default list and the plots then know it.
"""

from __future__ import annotations

import functools
import zlib
from collections.abc import Mapping

from .base import Channel as Channel
from .base import Estimator as Estimator
from .base import Gain as Gain
from .base import Sample as Sample
from .dob import DisturbanceObserver as DisturbanceObserver
from .eso import ExtendedStateObserver as ExtendedStateObserver
from .kalman import KalmanFilter as KalmanFilter
from .model import ModelCompensator as ModelCompensator
from .nlga_filter import NLGAFilter as NLGAFilter
from .references import NoCompensation as NoCompensation
from .references import Oracle as Oracle
from .super_twisting import SuperTwistingObserver as SuperTwistingObserver

COMPARABLE_BANDWIDTH = 12.0
"""rad/s: the bandwidth at which the default gains are set, the NLGA filter's at the paper's
gains (once converged its estimate follows ``f_hat' = beta (f - f_hat)``, beta = 12 1/s)."""

PAPER = ("none", "nlga", "model", "oracle")
"""The paper's compensators: none, the NLGA filter, the model-based one, the true friction."""

_REGISTRY: dict[str, Estimator] = {}
SHIPPED = (*PAPER, "eso", "dob", "kalman", "super_twisting")

_RUNS = ("selected", "always", "never")
_PALETTE = ("C8", "C9", "k", "m", "y", "c")


def register(estimator: Estimator) -> Estimator:
    """Make ``estimator`` selectable by its name (``compensator.kind``); returns it.

    Its gains become the scenario section :attr:`Estimator.section` (default: its name), it
    joins the compensator kinds (after the ones already registered: a selector built before
    has fewer entries), and the tools list it. Re-registering an equal estimator is a no-op;
    registering another object under a shipped name is refused.

    Raises:
        TypeError: not an :class:`Estimator` instance.
        ValueError: a taken or malformed name, ``Params`` fields that are not the gains' names,
            an unknown ``runs``.
    """
    if not isinstance(estimator, Estimator):
        raise TypeError(f"{estimator!r} is not a jaxftc.estimators.Estimator instance")
    name = getattr(type(estimator), "name", None)
    if not (isinstance(name, str) and name.isidentifier() and name.islower()):
        raise ValueError(f"estimator name {name!r}: must be a lower-case Python identifier")
    current = _REGISTRY.get(name)
    if current is not None and current != estimator and name in SHIPPED:
        raise ValueError(f"estimator name {name!r} is taken by a shipped estimator")
    gain_names = tuple(g.name for g in estimator.gains)
    fields = tuple(getattr(estimator.Params, "_fields", ()))
    if fields != gain_names:
        raise ValueError(
            f"estimator {name!r}: Params fields {fields} must be the gains' names {gain_names}"
        )
    if estimator.runs not in _RUNS:
        raise ValueError(f"estimator {name!r}: runs = {estimator.runs!r} is not one of {_RUNS}")
    _REGISTRY[name] = estimator
    _sections.cache_clear()
    return estimator


def unregister(name: str) -> None:
    """Forget a user's estimator ``name`` (a shipped one cannot be removed).

    Raises:
        KeyError: an unknown name. ValueError: a shipped estimator.
    """
    if name in SHIPPED:
        raise ValueError(f"estimator {name!r} is shipped with jaxftc and cannot be unregistered")
    get(name)
    del _REGISTRY[name]
    _sections.cache_clear()


def kinds() -> tuple[str, ...]:
    """Names of every registered estimator (the ``compensator.kind`` values), in selector
    order: the paper's four, the shipped rivals, then a user's in registration order."""
    return tuple(_REGISTRY)


def names() -> tuple[str, ...]:
    """The estimators whose gains are a scenario section of their own name (``[eso]``) and
    sit in ``LoopParams.estimators``: the rival channel estimators and a user's."""
    return own_sections()


def selected() -> tuple[str, ...]:
    """The estimators a loop compiles in only when a compensator selects them (the rival
    channel estimators and a user's): ``runs == "selected"``."""
    return tuple(k for k, e in _REGISTRY.items() if e.runs == "selected")


def buildable() -> tuple[str, ...]:
    """The estimators a controller can run (all but ``none`` and ``oracle``)."""
    return tuple(k for k, e in _REGISTRY.items() if e.buildable and e.runs != "never")


def own_sections() -> tuple[str, ...]:
    """Estimators whose gains are a scenario section of their own name, whose ``Params`` sit
    in ``LoopParams.estimators`` (the rivals and a user's), in registry order."""
    return tuple(
        k
        for k, e in _REGISTRY.items()
        if e.params_field is None and e.section is None and e.gains and e.runs != "never"
    )


@functools.cache
def _sections() -> dict[str, tuple[str, ...]]:
    out: dict[str, list[str]] = {}
    for k, e in _REGISTRY.items():
        if e.gains:
            out.setdefault(e.scenario_section, []).append(k)
    return {s: tuple(v) for s, v in out.items()}


def in_section(section: str) -> tuple[str, ...]:
    """The estimators whose gains live in scenario section ``section``."""
    return _sections().get(section, ())


def color(name: str) -> str:
    """Matplotlib colour of estimator ``name``'s curves: its own, else one picked from the
    name (the same in every figure), also for a name that is not registered."""
    e = _REGISTRY.get(name)
    if e is not None and e.color:
        return e.color
    return _PALETTE[zlib.crc32(name.encode()) % len(_PALETTE)]


def check_channel(name: str, plant, nominal) -> None:
    """Refuse estimator ``name`` on ``plant`` when the channel does not meet its needs.

    An estimator that divides by ``M1`` (:attr:`Estimator.divides_by_m1`: ``eso``, ``dob``,
    ``super_twisting``) needs ``M1`` of one sign over the plant's design-check states
    (:meth:`~jaxftc.plants.Plant.sample_states`; the NLGA design already needs ``M1 != 0`` at
    each): where ``M1`` changes sign the estimate passes through a division by zero.

    Raises:
        DesignError: naming the estimator, the plant and two states of opposite ``M1``.
    """
    import jax.numpy as jnp
    import numpy as np

    from ..nlga import DesignError

    estimator = get(name)
    if not estimator.divides_by_m1:
        return
    states = np.asarray(plant.sample_states(), np.float64)
    dtype = jnp.asarray(nominal[0]).dtype
    m1 = np.asarray(_m1_at_states(plant)(jnp.asarray(states, dtype), nominal))
    if np.all(m1 > 0) or np.all(m1 < 0):
        return

    def where(i):
        pairs = zip(plant.state_names, states[i].tolist(), strict=True)
        return ", ".join(f"{n} = {v:.3g}" for n, v in pairs)

    i, j = int(np.argmax(m1)), int(np.argmin(m1))
    raise DesignError(
        f"compensator.kind = {name!r} divides by M1, which changes sign on plant "
        f"{plant.name!r}: M1 = {m1[i]:.3g} at {where(i)} and {m1[j]:.3g} at {where(j)} "
        "(use nlga or kalman, which do not divide by M1)"
    )


@functools.cache
def _m1_at_states(plant):
    """``M1`` of ``plant``'s decoupled output at a batch of states, ``(states, nominal)``, as
    one compiled program kept per plant (as :func:`jaxftc.nlga.plant_design` keeps its
    checks): the closed form where the plant has one (checked by the design, which runs
    first). Eagerly, every primitive of the autodiff ``M1`` compiles on its own (4.3 s of a
    build against 0.6 s, on a loaded core); a fresh program per call recompiled at every
    build of a loop that divides by ``M1``."""
    import jax

    from ..nlga import plant_output

    out = plant_output(plant)

    def m1(x, nominal):
        return out.m1(tuple(x[j] for j in range(plant.n_states)), nominal)

    return jax.jit(jax.vmap(m1, (0, None)))


def scenario_gains(scenario) -> dict[str, dict[str, float]]:
    """The gains of every estimator with a section of its own (:func:`names`) for
    ``scenario``, the derived defaults resolved (each estimator's
    :meth:`~jaxftc.estimators.Estimator.derive`).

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
    import jax.numpy as jnp
    import numpy as np

    s = scenario
    given = {
        name: {g.name: getattr(getattr(s, name), g.name) for g in get(name).gains}
        for name in names()
    }
    if all(v is not None for gains in given.values() for v in gains.values()):
        return given
    model = s.plant_model
    nominal = model.params(s.nominal)
    x0, _ = model.equilibrium(nominal)
    x0 = jnp.asarray(np.asarray(x0, np.float64), nominal[0].dtype)
    m1, dy = _channel_program(model)(nominal, x0)
    m1, dy = abs(float(m1)), np.asarray(dy, np.float64)
    sigma = np.asarray(s.noise.state_std, np.float64)
    floor = (1e-6 * float(np.sum(np.abs(dy) * np.asarray(model.state_scale()))) or 1e-12) ** 2
    r = max(float(np.sum((dy * sigma) ** 2)), floor)
    fr = s.friction
    force = max(fr.coulomb, fr.static) + abs(fr.offset) or 1.0
    channel = Channel(m1, r, force, COMPARABLE_BANDWIDTH, s.simulation.sample_time)
    return {name: get(name).derive(g, channel) for name, g in given.items()}


@functools.cache
def _channel_program(model):
    import jax

    return jax.jit(functools.partial(_channel_at, model))


def _channel_at(model, nominal, x0):
    # ``M1`` and the output's gradient at x0, as one compiled program (eagerly, every
    # primitive compiles on its own: about a second of a build).
    import jax

    from ..nlga import plant_output

    out = plant_output(model)
    n = model.n_states
    m1 = out.m1(tuple(x0[j] for j in range(n)), nominal)
    dy = jax.grad(lambda x: out.output(tuple(x[j] for j in range(n)), nominal))(x0)
    return m1, dy


class _Colors(Mapping):
    """Estimator name -> plot colour (:func:`color`: a colour for every name, registered or
    not), over the registry as it is when read."""

    def __getitem__(self, name: str) -> str:
        return color(name)

    def get(self, name, default=None):
        return color(name)

    def __iter__(self):
        return iter(kinds())

    def __len__(self) -> int:
        return len(_REGISTRY)


COLORS: Mapping[str, str] = _Colors()
"""Every estimator's plot colour, read from the registry (:func:`color`)."""


def get(name: str) -> Estimator:
    """The estimator called ``name``.

    Raises:
        KeyError: for an unknown name, listing the known ones.
    """
    try:
        return _REGISTRY[name]
    except (KeyError, TypeError):
        raise KeyError(f"unknown estimator {name!r} (known: {', '.join(_REGISTRY)})") from None


for _estimator in (
    NoCompensation(),
    NLGAFilter(),
    ModelCompensator(),
    Oracle(),
    ExtendedStateObserver(),
    DisturbanceObserver(),
    KalmanFilter(),
    SuperTwistingObserver(),
):
    register(_estimator)
