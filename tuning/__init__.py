"""Gradient-based tuning of the NLGA filter gains (and other scenario floats) through the whole
closed loop, robust over the Monte Carlo scenario distribution.

``jaxftc tune`` (or ``python -m tuning``) runs :func:`tune`: Adam in log space with bounds on
the expected friction-estimate MSE of a fixed batch of runs (common random numbers), with a
smooth friction surrogate for the gradients; then an honest evaluation with the exact friction
on held-out seeds, and a coarse grid search of the same objective as a check.

The names below are imported on first use (PEP 562): loading the ``tune`` command (its entry
point, :mod:`tuning.cli`) does not import JAX, optax or matplotlib.
"""

# First (it imports nothing heavy): in a command's process (``python -m tuning``) it makes a
# Ctrl-C during the imports one line and exit code 130, from here on
# (jaxftc.cli.interrupts.quit_while_importing).
import jaxftc.cli as _cli  # noqa: F401

_NAMES = {
    "TERMS": ("config", "TERMS"),
    "TuningConfig": ("config", "TuningConfig"),
    "Objective": ("objective", "Objective"),
    "evaluate": ("objective", "evaluate"),
    "loss": ("objective", "loss"),
    "run_keys": ("objective", "run_keys"),
    "value_and_grad": ("objective", "value_and_grad"),
    "Result": ("optimize", "Result"),
    "minimize": ("optimize", "minimize"),
    "ALIASES": ("parameters", "ALIASES"),
    "TUNABLE": ("parameters", "TUNABLE"),
    "ParameterSet": ("parameters", "ParameterSet"),
    "resolve": ("parameters", "resolve"),
    "tune": ("run", "tune"),
    "TuningFailed": ("run", "TuningFailed"),
    "monte_carlo_setting": ("setting", "monte_carlo_setting"),
}
"""Public name -> (submodule, attribute)."""

__all__ = sorted(_NAMES)


def __getattr__(name: str):
    import importlib

    if name not in _NAMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    module, attribute = _NAMES[name]
    value = getattr(importlib.import_module(f"{__name__}.{module}"), attribute)
    globals()[name] = value
    return value


def __dir__():
    return sorted({*globals(), *__all__})
