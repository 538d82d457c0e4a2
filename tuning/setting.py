"""The runs ``jaxftc tune`` optimises over: those of ``jaxftc montecarlo`` for the same table.

The ``[montecarlo]`` table holds the scenario distribution (:mod:`jaxftc.distribution`) and the
Monte Carlo tool's settings. Four of those settings say what a Monte Carlo run *is*, and tuning
applies them the same way, with the same defaults, so that the gains are tuned for what
``jaxftc montecarlo`` measures:

====================  =======  ==========================================
key                   default  applied to
====================  =======  ==========================================
duration              20.0     ``simulation.duration``, s
switch_on             0.0      ``compensator.switch_on``, s
divergence_angle      1.0      ``simulation.divergence_angle``, rad
divergence_position   5.0      ``simulation.divergence_position``, m
====================  =======  ==========================================

The other settings (``runs``, ``chunk_size``, ``seed``, ``envelope_*``) are the Monte Carlo
tool's own and are ignored here. This module depends on :mod:`jaxftc` only (the layout rule);
``tests/test_tuning.py`` checks it against ``montecarlo.from_tables``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from jaxftc import Scenario, ScenarioError
from jaxftc.distribution import Distribution

HORIZON = {
    "duration": ("simulation.duration", 20.0, False, False),
    "switch_on": ("compensator.switch_on", 0.0, True, False),
    "divergence_angle": ("simulation.divergence_angle", 1.0, False, True),
    "divergence_position": ("simulation.divergence_position", 5.0, False, True),
}
"""key -> (scenario field, default, zero allowed, inf allowed)."""

MONTECARLO_SETTINGS = (
    "runs",
    "chunk_size",
    "seed",
    *HORIZON,
    "envelope_runs",
    "envelope_samples",
)
"""Keys of ``[montecarlo]`` that are settings of the Monte Carlo tool, not distributions."""


def monte_carlo_setting(
    scenario: Scenario, table: Mapping[str, Any] | None
) -> tuple[Scenario, Distribution]:
    """The scenario of a Monte Carlo run and the distribution, from the raw table.

    Raises:
        ScenarioError: one line naming ``montecarlo.<key>``, the value and the rule.
    """
    table = dict(table or {})
    overrides = {}
    for key, (field, default, zero, inf) in HORIZON.items():
        value = table.get(key, default)
        rule = (">= 0" if zero else "> 0") + (" (inf allowed)" if inf else "")
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        if ok:
            value = float(value)
            ok = not math.isnan(value) and (inf or math.isfinite(value))
            ok = ok and (value >= 0 if zero else value > 0)
        if not ok:
            raise ScenarioError(f"montecarlo.{key} = {value!r}: must be a number {rule}")
        overrides[field] = value
    distribution = Distribution.from_table(table, ignore=MONTECARLO_SETTINGS)
    return scenario.with_overrides(overrides), distribution
