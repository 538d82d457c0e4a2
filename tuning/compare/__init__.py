"""Which friction estimator? ``jaxftc compare`` tunes every estimator alike and ranks them.

``jaxftc compare`` / ``python -m tuning.compare`` (:mod:`tuning.compare.cli`). In Python::

    import jaxftc
    from tuning import compare
    cfg = compare.from_table({"plants": ["two_mass"], "runs": 200}, ["two_mass"])
    board = compare.compare(cfg, {"two_mass": jaxftc.default_scenario("two_mass")}, {}, "out/c")

Modules: :mod:`~tuning.compare.config` (the ``[compare]`` table), :mod:`~tuning.compare.run`
(the jobs: :func:`tuning.tune` per estimator, :func:`montecarlo.run` per gain set),
:mod:`~tuning.compare.leaderboard` (statistics, tables, plots). Built on the public APIs of
``jaxftc``, ``tuning`` and ``montecarlo``, and the command layer :mod:`jaxftc.cli`.
"""

from .config import CompareConfig as CompareConfig
from .config import from_table as from_table
from .run import compare as compare
