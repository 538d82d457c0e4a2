"""jaxftc: friction compensation as active fault-tolerant control, in JAX.

A disturbance-decoupled NLGA adaptive filter estimates the friction on a cart-pole online, and
its estimate is added to an LQR controller (paper in ``shared/paper``; equations in MODEL.md).
"""

from . import adaptive_filter as adaptive_filter
from . import compensators as compensators
from . import friction as friction
from . import lqr as lqr
from . import nlga as nlga
from . import plant as plant
from . import reference as reference
from .metrics import Metrics as Metrics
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
from .scenario import load as load_scenario  # noqa: F401  (public alias)

__version__ = "0.1.0"
