"""The runs ``jaxftc tune`` optimises over: those of ``jaxftc montecarlo`` for the same table.

The ``[montecarlo]`` table holds the scenario distribution and the settings that say what a
Monte Carlo run is (``duration``, ``switch_on``, ``state_limit``); both are defined once, by
the Monte Carlo tool (its public :func:`montecarlo.monte_carlo_scenario`, over
:mod:`jaxftc.distribution`), so the gains are tuned for what
``jaxftc montecarlo`` measures. The Monte Carlo tool's own settings (``runs``, ``chunk_size``,
``seed``, ``envelope_*``) are ignored here.
"""

from __future__ import annotations

from montecarlo import monte_carlo_scenario as monte_carlo_setting  # noqa: F401
