"""Gradient-based tuning of the NLGA filter gains (and other scenario floats) through the whole
closed loop, robust over the Monte Carlo scenario distribution (issue 4).

``jaxftc tune`` (or ``python -m tuning``) runs :func:`tune`: Adam in log space with bounds on
the expected friction-estimate MSE of a fixed batch of runs (common random numbers), with a
smooth friction surrogate for the gradients; then an honest evaluation with the exact friction
on held-out seeds, and a coarse grid search of the same objective as a check.
"""

from .config import TERMS as TERMS
from .config import TuningConfig as TuningConfig
from .objective import Objective as Objective
from .objective import evaluate as evaluate
from .objective import loss as loss
from .objective import run_keys as run_keys
from .objective import value_and_grad as value_and_grad
from .optimize import Result as Result
from .optimize import minimize as minimize
from .parameters import ALIASES as ALIASES
from .parameters import TUNABLE as TUNABLE
from .parameters import ParameterSet as ParameterSet
from .parameters import resolve as resolve
from .run import tune as tune
from .setting import monte_carlo_setting as monte_carlo_setting
