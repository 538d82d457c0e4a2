"""jaxftc: friction compensation as active fault-tolerant control, in JAX.

A disturbance-decoupled NLGA adaptive filter estimates the friction on a mechanical plant online,
and its estimate is added to a state-feedback (LQR) controller. Plants: :mod:`jaxftc.plants`
(the paper's cart-pole, a two-mass servo drive, the EMPS linear axis, or your own); equations in
``docs/model.md``.
"""

from . import adaptive_filter as adaptive_filter
from . import compensators as compensators
from . import friction as friction
from . import lqr as lqr
from . import nlga as nlga
from . import plants as plants
from . import reference as reference
from .metrics import Metrics as Metrics
from .nlga import DesignError as DesignError
from .plants import Plant as Plant
from .rollout import ClosedLoop as ClosedLoop
from .rollout import LoopConfig as LoopConfig
from .rollout import LoopParams as LoopParams
from .rollout import Trajectory as Trajectory
from .rollout import build as build
from .rollout import rollout as rollout
from .rollout import rollout_metrics as rollout_metrics
from .rollout import simulate as simulate
from .scenario import Scenario as Scenario
from .scenario import ScenarioError as ScenarioError
from .scenario import default as default_scenario  # noqa: F401  (public alias)
from .scenario import load as load_scenario  # noqa: F401  (public alias)

__version__ = "0.1.0"
