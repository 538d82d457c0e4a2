"""The Monte Carlo configuration: the ``[montecarlo]`` table, validated, and its identity on disk.

Settings of the ``[montecarlo]`` table (every other key of the table is a parameter distribution,
see :mod:`jaxftc.distribution`):

==================== ======= ===============================================================
key                  default meaning
==================== ======= ===============================================================
runs                 1000    number of sampled scenarios N (each runs every compensator)
chunk_size           256     most runs per compiled chunk (lowered so that the last chunk is
                             not mostly padding, rounded up to a multiple of the devices)
seed                 (sim.)  root PRNG seed; default ``simulation.seed``
duration             20.0    horizon, s (sets ``simulation.duration``)
switch_on            0.0     compensation on from, s (sets ``compensator.switch_on``)
state_limit          (plant) |state| past which a run is diverged, per state (the plant's
                             ``divergence_limits``; cart-pole: 5 m and 1 rad)
envelope_runs        256     runs recorded (decimated, in the chunks' pass) for the
                             friction-error envelope plot
envelope_samples     200     time samples of that envelope (about: a divisor of the steps)
compensators         (four)  the compensators run on every sampled scenario (common random
                             numbers): default ``none, nlga, model, oracle``; any of
                             ``jaxftc.compensators.ALL`` (the rival estimators too)
==================== ======= ===============================================================

``duration``, ``switch_on`` and ``state_limit`` are applied to the scenario (they are what the
Monte Carlo runs, and what ``jaxftc tune`` optimises over: :func:`monte_carlo_scenario`); the
metrics window follows ``[metrics]`` (default: from switch-on to the end).
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from jaxftc import Scenario
from jaxftc import estimators as _estimators
from jaxftc.compensators import KINDS as _KINDS
from jaxftc.distribution import Distribution
from jaxftc.fields import STATES, coerce, integer, names, spec
from jaxftc.scenario import toml_value as _toml_value

RUN_SETTINGS = {
    "duration": ("simulation.duration", spec(20.0, float, low=0.0, low_open=True)),
    "switch_on": ("compensator.switch_on", spec(0.0, float, low=0.0)),
    "state_limit": (
        "simulation.state_limit",
        spec(None, tuple, low=0.0, low_open=True, length=STATES, allow_inf=True),
    ),
}
"""Keys of ``[montecarlo]`` that say what a Monte Carlo run *is* (every tool sampling the
distribution applies them the same way): key -> (scenario field, rule). Defaults: 20 s,
compensation from t = 0, the plant's divergence limits."""

SETTINGS = (
    "runs",
    "chunk_size",
    "seed",
    *RUN_SETTINGS,
    "envelope_runs",
    "envelope_samples",
    "compensators",
)
"""Keys of ``[montecarlo]`` that are settings, not parameter distributions."""


def monte_carlo_scenario(scenario: Scenario, table: Mapping[str, Any] | None):
    """The scenario of a Monte Carlo run and the distribution, from a raw ``[montecarlo]`` table.

    Applies :data:`RUN_SETTINGS` to ``scenario`` and parses every other key but
    :data:`SETTINGS` as a parameter distribution over the scenario's plant.

    Returns:
        ``(scenario, distribution)``.

    Raises:
        ScenarioError: one line naming ``montecarlo.<key>``, the value and the rule.
    """
    table = dict(table or {})
    plant = scenario.plant_model
    defaults = {"state_limit": list(plant.divergence_limits)}
    overrides = {}
    for key, (field, rule) in RUN_SETTINGS.items():
        value = table.get(key, defaults.get(key, rule.default))
        overrides[field] = coerce(f"montecarlo.{key}", value, rule.metadata, plant.n_states)
    overrides = {k: list(v) if isinstance(v, tuple) else v for k, v in overrides.items()}
    distribution = Distribution.from_table(table, ignore=SETTINGS, plant=plant)
    return scenario.with_overrides(overrides), distribution


@dataclass(frozen=True)
class MonteCarloConfig:
    """A validated Monte Carlo: the scenario it perturbs, the distribution and the settings."""

    scenario: Scenario
    distribution: Distribution
    runs: int = 1000
    chunk_size: int = 256
    seed: int = 0
    envelope_runs: int = 256
    envelope_samples: int = 200
    compensators: tuple[str, ...] = _KINDS

    @property
    def dtype(self) -> str:
        return self.scenario.simulation.dtype

    def settings(self) -> dict[str, Any]:
        sim = self.scenario.simulation
        return {
            "runs": self.runs,
            "chunk_size": self.chunk_size,
            "seed": self.seed,
            "duration": sim.duration,
            "switch_on": self.scenario.compensator.switch_on,
            "state_limit": list(sim.state_limit),
            "envelope_runs": self.envelope_runs,
            "envelope_samples": self.envelope_samples,
            "compensators": list(self.compensators),
        }

    def to_dict(self) -> dict[str, Any]:
        """Nested plain dict: the identity of a Monte Carlo output directory."""
        return {
            "scenario": self.scenario.to_dict(),
            "montecarlo": {**self.settings(), **self.distribution.to_dict()},
        }

    def to_toml(self) -> str:
        """A TOML file that ``--config`` reads back to an equal configuration."""
        lines = [self.scenario.to_toml(comments=False), "[montecarlo]"]
        for key, value in self.settings().items():
            lines.append(f"{key} = {_toml_value(value)}")
        for name, entry in self.distribution.to_dict().items():
            inner = ", ".join(f"{k} = {_toml_value(v)}" for k, v in entry.items())
            lines.append(f"{_toml_value(name)} = {{ {inner} }}")
        return "\n".join(lines) + "\n"


def _int(table: Mapping[str, Any], key: str, default: int, low: int) -> int:
    return integer(table, key, default, low, "montecarlo")


def from_tables(
    scenario: Scenario,
    table: Mapping[str, Any] | None,
    *,
    runs: int | None = None,
    chunk_size: int | None = None,
    seed: int | None = None,
    dtype: str | None = None,
) -> MonteCarloConfig:
    """Validated configuration from the scenario and its raw ``[montecarlo]`` table.

    Keyword arguments (the CLI's ``--runs`` etc.) take precedence over the table.

    Raises:
        ScenarioError: one line naming the field, the value and the rule.
    """
    table = dict(table or {})
    for key, value in (("runs", runs), ("chunk_size", chunk_size), ("seed", seed)):
        if value is not None:
            table[key] = value
    n = _int(table, "runs", 1000, 1)
    chunk = _int(table, "chunk_size", 256, 1)
    root_seed = _int(table, "seed", scenario.simulation.seed, 0)
    env_runs = _int(table, "envelope_runs", 256, 0)
    env_samples = _int(table, "envelope_samples", 200, 2)
    kinds = compensator_list(table.get("compensators", list(_KINDS)))
    scenario, distribution = monte_carlo_scenario(scenario, table)
    overrides = {"simulation.seed": root_seed}
    if dtype is not None:
        overrides["simulation.dtype"] = dtype
    scenario = scenario.with_overrides(overrides)
    return MonteCarloConfig(
        scenario, distribution, n, chunk, root_seed, env_runs, env_samples, kinds
    )


def compensator_list(value, field: str = "montecarlo.compensators") -> tuple[str, ...]:
    """Validated list of compensator kinds (non-empty, known, no repeats)."""
    return names(value, field, _estimators.kinds())


def from_toml_file(path: str | Path) -> MonteCarloConfig:
    """Read a configuration written by :meth:`MonteCarloConfig.to_toml`."""
    data = tomllib.loads(Path(path).read_text())
    table = data.pop("montecarlo", {})
    return from_tables(Scenario.from_dict(data), table)


def same(a: MonteCarloConfig, b: MonteCarloConfig) -> bool:
    """Whether two configurations are the same Monte Carlo (every setting and distribution)."""
    return a.to_dict() == b.to_dict()


__all__ = [
    "RUN_SETTINGS",
    "SETTINGS",
    "MonteCarloConfig",
    "from_tables",
    "from_toml_file",
    "monte_carlo_scenario",
    "same",
]
