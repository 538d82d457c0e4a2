"""Plants: the interface (:class:`Plant`) and the shipped plants, looked up by name.

``get("two_mass")`` returns a plant; :func:`register` adds a user's own (a :class:`Plant`
subclass instance), after which ``[plant] kind = "NAME"`` selects it in a scenario.
"""

from __future__ import annotations

from .base import Parameter as Parameter
from .base import Plant as Plant
from .base import State as State
from .base import stack as stack
from .cart_pole import CartPole as CartPole
from .linear_axis import LinearAxis as LinearAxis
from .two_mass import TwoMass as TwoMass

_REGISTRY: dict[str, Plant] = {}
SHIPPED = ("cart_pole", "two_mass", "linear_axis")


def register(plant: Plant) -> Plant:
    """Make ``plant`` selectable by its name (``[plant] kind``); returns it.

    Registering another object under a shipped plant's name is refused; re-registering an
    equal plant is a no-op."""
    if not isinstance(plant, Plant):
        raise TypeError(f"{plant!r} is not a jaxftc.plants.Plant")
    current = _REGISTRY.get(plant.name)
    if current is not None and current != plant and plant.name in SHIPPED:
        raise ValueError(f"plant name {plant.name!r} is taken by a shipped plant")
    _REGISTRY[plant.name] = plant
    return plant


def names() -> tuple[str, ...]:
    """Names of every registered plant (shipped ones first)."""
    return tuple(_REGISTRY)


def get(name: str | Plant) -> Plant:
    """The plant called ``name`` (a :class:`Plant` is returned as is, after registering it).

    Raises:
        KeyError: for an unknown name, listing the valid ones.
    """
    if isinstance(name, Plant):
        return register(name)
    try:
        return _REGISTRY[name]
    except (KeyError, TypeError):
        raise KeyError(f"unknown plant {name!r} (valid: {', '.join(_REGISTRY)})") from None


for _plant in (CartPole(), TwoMass(), LinearAxis()):
    register(_plant)
