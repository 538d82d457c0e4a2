"""jaxftc: friction compensation as active fault-tolerant control, in JAX.

A disturbance-decoupled NLGA adaptive filter estimates the friction on a mechanical plant online,
and its estimate is added to a state-feedback (LQR) controller. Plants: :mod:`jaxftc.plants`
(the paper's cart-pole, a two-mass servo drive, the EMPS linear axis, or your own); equations in
``docs/model.md``.

The names below are imported on first use (PEP 562), so that ``import jaxftc`` and a command
line refusing bad input do not pay for JAX, python-control and matplotlib until they are needed.
Importing the library changes nothing in the process (no signal handler, no plotting backend);
the command lines built on it are :mod:`jaxftc.cli`.
"""

import sys as _sys
import types as _types

__version__ = "0.1.0"

_SUBMODULES = (
    "adaptive_filter",
    "compensators",
    "distribution",
    "estimators",
    "export",
    "friction",
    "lqr",
    "names",
    "nlga",
    "plants",
    "records",
    "reference",
    "streams",
)
_NAMES = {
    "Metrics": ("metrics", "Metrics"),
    "DesignError": ("nlga", "DesignError"),
    "Plant": ("plants", "Plant"),
    "ClosedLoop": ("rollout", "ClosedLoop"),
    "LoopConfig": ("rollout", "LoopConfig"),
    "LoopParams": ("rollout", "LoopParams"),
    "Trajectory": ("rollout", "Trajectory"),
    "LoopState": ("rollout", "LoopState"),
    "StepOutput": ("rollout", "StepOutput"),
    "build": ("rollout", "build"),
    "init": ("rollout", "init"),
    "step": ("rollout", "step"),
    "estimator_gains": ("estimators", "scenario_gains"),
    "rollout": ("rollout", "rollout"),
    "rollout_metrics": ("rollout", "rollout_metrics"),
    "rollout_estimate_error": ("rollout", "rollout_estimate_error"),
    "simulate": ("rollout", "simulate"),
    "run_failure": ("failure", "run_failure"),
    "Scenario": ("scenario", "Scenario"),
    "ScenarioError": ("fields", "ScenarioError"),
    "default_scenario": ("scenario", "default"),
    "load_scenario": ("scenario", "load"),
}
"""Public name -> (submodule, attribute)."""

__all__ = sorted((*_SUBMODULES, *_NAMES, "__version__"))


def __getattr__(name: str):
    import importlib

    if name in _SUBMODULES:
        value = importlib.import_module(f"{__name__}.{name}")
    elif name in _NAMES:
        module, attribute = _NAMES[name]
        value = getattr(importlib.import_module(f"{__name__}.{module}"), attribute)
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted({*globals(), *__all__})


class _Package(_types.ModuleType):
    """The package's module: importing the submodule :mod:`jaxftc.rollout` binds the package
    attribute ``rollout`` to the submodule (the import system does it), which would hide the
    function ``jaxftc.rollout``; that binding is left out, so the name stays the function."""

    def __setattr__(self, name, value):
        if (
            name in _NAMES
            and isinstance(value, _types.ModuleType)
            and value.__name__ == f"{__name__}.{name}"
        ):
            return
        super().__setattr__(name, value)


_sys.modules[__name__].__class__ = _Package
