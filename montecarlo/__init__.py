"""Robustness Monte Carlo of the friction compensators, on jaxftc's public API.

``jaxftc montecarlo`` / ``python -m montecarlo`` (:mod:`montecarlo.cli`). In Python::

    from montecarlo import from_tables, run
    cfg = from_tables(jaxftc.Scenario(), {"runs": 100})
    summary = run(cfg, "out/mc")

Modules: :mod:`~montecarlo.config` (the ``[montecarlo]`` table), :mod:`~montecarlo.engine`
(compiled, sharded chunks, keys ``fold_in(root, i)``), :mod:`~montecarlo.store` (output
directory, atomic chunk files, resume), :mod:`~montecarlo.stats` (intervals),
:mod:`~montecarlo.report` (CSV, summary, plots), :mod:`~montecarlo.runner`.
"""

# First: in ``python -m montecarlo`` a Ctrl-C while the modules below import (JAX) is then one
# line and exit code 130 (jaxftc.cli.interrupts.quit_while_importing).
import jaxftc.cli  # noqa: F401

from .config import MonteCarloConfig as MonteCarloConfig
from .config import from_tables as from_tables
from .config import monte_carlo_scenario as monte_carlo_scenario
from .runner import run as run
