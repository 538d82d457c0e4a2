"""The runs ``jaxftc tune`` optimises over: those of ``jaxftc montecarlo`` for the same table.

The ``[montecarlo]`` table holds the scenario distribution and the settings that say what a
Monte Carlo run is (``duration``, ``switch_on``, the divergence limits); both are defined once,
in :mod:`jaxftc.distribution` (:data:`~jaxftc.distribution.RUN_SETTINGS`,
:func:`~jaxftc.distribution.monte_carlo_scenario`), so the gains are tuned for what
``jaxftc montecarlo`` measures. The Monte Carlo tool's own settings (``runs``, ``chunk_size``,
``seed``, ``envelope_*``) are ignored here.
"""

from __future__ import annotations

from jaxftc.distribution import monte_carlo_scenario as monte_carlo_setting  # noqa: F401
