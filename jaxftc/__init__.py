"""jaxftc: friction compensation as active fault-tolerant control, in JAX.

A disturbance-decoupled NLGA adaptive filter estimates the friction on a mechanical plant online,
and its estimate is added to a state-feedback (LQR) controller. Plants: :mod:`jaxftc.plants`
(the paper's cart-pole, a two-mass servo drive, the EMPS linear axis, or your own); equations in
``docs/model.md``.

The names below are imported on first use (PEP 562), so that ``import jaxftc`` and a command
line refusing bad input do not pay for JAX, python-control and matplotlib until they are needed.
"""

import sys as _sys
import types as _types

__version__ = "0.1.0"

_SUBMODULES = ("adaptive_filter", "compensators", "friction", "lqr", "nlga", "plants", "reference")
_NAMES = {
    "Metrics": ("metrics", "Metrics"),
    "DesignError": ("nlga", "DesignError"),
    "Plant": ("plants", "Plant"),
    "ClosedLoop": ("rollout", "ClosedLoop"),
    "LoopConfig": ("rollout", "LoopConfig"),
    "LoopParams": ("rollout", "LoopParams"),
    "Trajectory": ("rollout", "Trajectory"),
    "build": ("rollout", "build"),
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


def _command_process() -> bool:
    """Whether this process is one of the command lines built on jaxftc (the ``jaxftc``
    console script, or ``python -m`` one of their modules), not a Python program using it."""
    import os

    if os.path.basename(_sys.argv[0] if _sys.argv else "") == "jaxftc":
        return True
    argv = iter(list(getattr(_sys, "orig_argv", ()))[1:])
    modules = {"jaxftc", "jaxftc.cli", "montecarlo", "montecarlo.cli", "tuning", "tuning.cli"}
    for a in argv:  # the interpreter's options, up to the module or script
        if a == "-m":
            return next(argv, None) in modules
        if a.startswith("-m"):
            return a[2:] in modules
        if a in ("-X", "-W"):
            next(argv, None)
        elif not a.startswith("-") or a.startswith("-c"):
            return False
    return False


def _interrupted_while_importing(signum, frame):
    import os

    os.write(2, b"jaxftc: interrupted\n")
    os._exit(130)  # jaxftc.cli.commandline.EXIT_INTERRUPTED


# A Ctrl-C while a command's modules are still importing (before jaxftc.cli.commandline.run
# installs its handler) is one line and exit 130, not a KeyboardInterrupt traceback. Only in a
# command's own process: a program that imports jaxftc keeps its own SIGINT handling.
if _command_process():
    import signal as _signal
    import threading as _threading

    if _threading.current_thread() is _threading.main_thread():
        if _signal.getsignal(_signal.SIGINT) is _signal.default_int_handler:
            _signal.signal(_signal.SIGINT, _interrupted_while_importing)
