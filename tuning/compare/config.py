"""The ``[compare]`` table: which plants and estimators, and the tuning and evaluation budget.

==================== ============ =========================================================
key                  default      meaning
==================== ============ =========================================================
plants               (all)        plants compared (``--plant``; default: every shipped one,
                                  or the ``--config`` file's plant)
estimators           (six)        estimators tuned and ranked: ``nlga, model, eso, dob,
                                  kalman, super_twisting``; ``none`` and ``oracle`` are
                                  always evaluated beside them as the floor and the ceiling
tune_steps           30           optimiser steps per estimator (the same for every one)
batch                16           training runs per step (common random numbers)
runs                 1000         held-out Monte Carlo runs, every estimator on each
seed                 0            root seed of the training runs; the held-out runs use
                                  ``seed + 1``, the Monte Carlo keys of ``jaxftc montecarlo``
learning_rate        0.1          Adam's peak step in log space
bound_factor         10.0         each gain is tuned within [default / f, default * f]
objective            (estimate)   the tuning objective, as ``jaxftc tune --objective``:
                                  default ``compensator_estimate`` (the mean square error
                                  of the friction estimate each compensator applies); e.g.
                                  ``"tracking"`` or ``"tracking=1,control_effort=0.01"``
==================== ============ =========================================================
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

from jaxftc import ScenarioError, plants
from jaxftc import estimators as _estimators
from jaxftc.fields import integer, names, number, spec

REFERENCES = tuple(k for k in _estimators.kinds() if k not in _estimators.buildable())
"""Evaluated beside the estimators, untuned: no compensation, and the true friction."""


def default_estimators() -> tuple[str, ...]:
    """The estimators ``jaxftc compare`` tunes and ranks by default: every registered one a
    controller can run (:func:`jaxftc.estimators.buildable`: a user's too)."""
    return _estimators.buildable()


def __getattr__(name: str):
    if name == "ESTIMATORS":  # read from the registry when asked for
        return default_estimators()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@dataclass(frozen=True)
class CompareConfig:
    """Validated settings of one comparison (see the module docstring)."""

    plants: tuple[str, ...]
    estimators: tuple[str, ...] = field(default_factory=default_estimators)
    tune_steps: int = 30
    batch: int = 16
    runs: int = 1000
    seed: int = 0
    learning_rate: float = 0.1
    bound_factor: float = 10.0
    objective: tuple[tuple[str, float], ...] = (("compensator_estimate", 1.0),)

    @property
    def heldout_seed(self) -> int:
        return self.seed + 1

    @property
    def kinds(self) -> tuple[str, ...]:
        """Every compensator evaluated: the references, then the estimators."""
        return REFERENCES + self.estimators

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["plants"], d["estimators"] = list(self.plants), list(self.estimators)
        d["objective"] = dict(self.objective)
        return d


def from_table(table: Mapping[str, Any] | None, default_plants) -> CompareConfig:
    """Validated configuration from the raw ``[compare]`` table (CLI options merged in).

    Raises:
        ScenarioError: one line naming ``compare.<key>``, the value and the rule.
    """
    table = dict(table or {})
    known = {"plants", "estimators", "tune_steps", "batch", "runs", "seed"}
    known |= {"learning_rate", "bound_factor", "objective"}
    for key in table:
        if key not in known:
            raise ScenarioError(f"unknown key compare.{key} (allowed: {', '.join(sorted(known))})")
    estimators = names(
        table.get("estimators", list(default_estimators())),
        "compare.estimators",
        tuple(k for k in _estimators.kinds() if k not in REFERENCES),
    )
    lr = number(
        "compare.learning_rate",
        table.get("learning_rate", 0.1),
        spec(0.1, float, low=0.0, low_open=True).metadata,
    )
    factor = number(
        "compare.bound_factor",
        table.get("bound_factor", 10.0),
        spec(10.0, float, low=1.0, low_open=True).metadata,
    )
    return CompareConfig(
        plants=names(table.get("plants", list(default_plants)), "compare.plants", plants.names()),
        estimators=estimators,
        tune_steps=integer(table, "tune_steps", 30, 1, "compare"),
        batch=integer(table, "batch", 16, 1, "compare"),
        runs=integer(table, "runs", 1000, 2, "compare"),
        seed=integer(table, "seed", 0, 0, "compare"),
        learning_rate=lr,
        bound_factor=factor,
        objective=_objective(table.get("objective", "compensator_estimate")),
    )


def _objective(value) -> tuple[tuple[str, float], ...]:
    from tuning import TuningConfig

    try:
        return TuningConfig.from_table({"objective": value}).objective
    except ScenarioError as e:
        raise ScenarioError(str(e).replace("tuning.objective", "compare.objective")) from None
