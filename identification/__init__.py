"""Identification: plant and friction parameters from a recorded run (``jaxftc identify``).

A record (:mod:`jaxftc.records`: time, the measured output, the applied input and, for a
closed-loop run, the reference) comes in; the scenario's parameters named like tuning's
(:mod:`tuning.parameters`, ``plant.mass``, ``friction.coulomb``, ...) are fitted to it; an
identified scenario goes out, which every command accepts as ``--config``.

Two methods:

- ``output_error`` (default, :mod:`identification.output_error`): the loop the record ran in is
  simulated (the scenario's controller driven by the recorded reference; or, for a record
  without a reference, the plant driven by the recorded input) and its parameters are fitted so
  that the simulated output matches the measured one, by Levenberg-Marquardt on the JAX
  residuals. Any parameter of the plant and its friction, nonlinear ones (Stribeck, LuGre)
  included; not biased by the noise of the measured output. The fit uses a smooth friction,
  ``sign(v) -> tanh(v / smoothing)``: a sign function has a zero derivative almost everywhere,
  so the gradient would not see the Coulomb force at all.
- ``idim`` (:mod:`identification.idim`): the inverse dynamic model by least squares, for a
  one-axis drive; fast and closed-form, but biased when the position is noisy.

The Python API is :func:`identify`; :func:`fit_loop` gives the loop a fit simulates.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from jaxftc import Scenario, ScenarioError
from jaxftc.records import Record

METHODS = ("output_error", "idim")
DEFAULT_SMOOTHING = 1e-4
"""The smallest default ``tanh`` smoothing of the friction's sign during an output-error fit, in
the sliding-velocity unit (m/s, rad/s): its bias is below the standard errors on EMPS-like
records (docs/identify.md). :func:`default_smoothing` raises it where RK4 needs it."""


def default_smoothing(scenario: Scenario) -> float:
    """The fit's default smoothing for ``scenario``: :data:`DEFAULT_SMOOTHING`, raised so that
    the smoothed friction's slope stays within explicit RK4's stability, ``h |g_v| Fs / eps
    <= 2`` (``h`` the integration step, ``g_v`` the input's gain on the sliding velocity, ``Fs``
    the larger of the Coulomb and breakaway forces): the linear axis keeps about 1e-4 m/s, the
    two-mass drive's light motor needs some 7e-3 rad/s."""
    plant = scenario.plant_model
    params = plant.params(scenario.plant, np.float64)
    x = tuple(float(v) for v in scenario.initial.state)
    gain = abs(float(plant.input_field(x, params)[plant.velocity_index]))
    fr = scenario.friction
    h = scenario.simulation.sample_time / scenario.simulation.substeps
    return max(DEFAULT_SMOOTHING, h * gain * max(fr.coulomb, fr.static) / 2.0)


__all__ = [
    "METHODS",
    "Identified",
    "default_params",
    "default_smoothing",
    "fit_loop",
    "fit_scenario",
    "identify",
]


def default_params(scenario: Scenario) -> list[str]:
    """The parameters fitted by default: every parameter of the plant, the static coefficients
    of its friction model and the friction offset."""
    from tuning.parameters import FRICTION_USES

    plant = [f"plant.{q.name}" for q in scenario.plant_model.parameters]
    uses = [u for u in FRICTION_USES[scenario.friction.model] if not u.startswith("lugre")]
    return [*plant, *(f"friction.{u}" for u in uses), "friction.offset"]


def _tracked_index(plant) -> int:
    n = plant.n_states
    for j in range(n):
        unit = tuple(1.0 if i == j else 0.0 for i in range(n))
        if float(plant.tracked_output(unit)) == 1.0:
            return j
    raise ScenarioError(f"plant {plant.name!r}: its tracked output is not one of its states")


def fit_scenario(scenario: Scenario, record: Record, smoothing: float | None) -> Scenario:
    """The scenario of the loop the record ran in, as a fit simulates it: the record's sample
    time and length, no noise and no disturbance (the fit compares the noise-free loop with the
    measurement), no compensator, the plant at rest at the record's first output, the friction
    ``tanh``-smoothed by ``smoothing`` (``None``: as the scenario has it). The recorded
    reference (or input) itself is attached by :func:`fit_loop` (from the record in memory,
    so the scenario needs no ``record.file``)."""
    plant = scenario.plant_model
    n = plant.n_states
    initial = [0.0] * n
    initial[_tracked_index(plant)] = float(record.output[0])
    overrides = {
        "simulation.sample_time": record.sample_time,
        "simulation.duration": record.n * record.sample_time,
        "noise.state_std": [0.0] * n,
        "disturbance.std": 0.0,
        "compensator.kind": "none",
        "compensator.switch_on": 0.0,
        "metrics.window_start": 0.0,
        "metrics.window_stop": record.n * record.sample_time,
        "initial.state": initial,
    }
    if smoothing is not None:
        overrides["friction.smoothing"] = smoothing
    if record.closed_loop:
        overrides["controller.input"] = "feedback"
    elif record.input is None:
        raise ScenarioError(
            f"record {record.source or '(arrays)'!r}: it has neither a reference nor an input, "
            "so nothing drives the loop (name record.reference or record.input)"
        )
    return scenario.with_overrides(overrides)


def fit_loop(scenario: Scenario, record: Record, dtype=None):
    """The :class:`~jaxftc.ClosedLoop` of ``scenario`` (:func:`fit_scenario`'s) following the
    record's reference (closed loop) or input (open loop), from the record in memory."""
    import jax.numpy as jnp

    from jaxftc import build, reference

    loop = build(scenario, dtype)
    dt = loop.params.sample_time.dtype
    recorded = reference.RecordedSignals(
        jnp.asarray(record.reference, dt) if record.closed_loop else None,
        None if record.closed_loop else jnp.asarray(record.input, dt),
        jnp.asarray(scenario.simulation.sample_time / record.sample_time, dt),
    )
    config = {"reference": "recorded"} if record.closed_loop else {"recorded_input": True}
    return loop.with_config(**config).replace(recorded=recorded)


@dataclass(frozen=True)
class Identified:
    """What :func:`identify` found.

    Attributes:
        method: ``output_error`` or ``idim``.
        names: the fitted parameters' scenario names.
        values, std_errors: ``(p,)``, in the scenario's units.
        correlation: ``(p, p)``.
        scenario: the input scenario with the identified values (``plant.*`` also written to
            ``nominal.*``: the model the estimators and the LQR design use).
        fit: the :class:`~identification.output_error.Fit` (``output_error``), else ``None``.
        idim: the :class:`~identification.idim.IdimResult` (``idim``; also computed beside an
            output-error fit of a record with an input, for the friction figure), or ``None``.
        rmse, relative_error: the output error of the identified loop (exact friction, as
            ``scenario`` has it) on the record; ``simulated`` its output there.
        validation: ``{"rmse", "relative_error", "source"}`` on a validation record, or ``None``.
        smoothing: the fit's friction smoothing.
        settings: what the fit was asked (starts, max_steps, seed, bounds, ...).
        wall_time: seconds.
    """

    method: str
    names: tuple[str, ...]
    values: np.ndarray
    std_errors: np.ndarray
    correlation: np.ndarray
    scenario: Scenario
    fit: object
    idim: object
    rmse: float
    relative_error: float
    validation: dict | None
    smoothing: float | None
    settings: dict
    wall_time: float
    simulated: np.ndarray = dataclasses.field(default=None, repr=False)

    def as_dict(self) -> dict[str, float]:
        """``{name: value}``."""
        return {n: float(v) for n, v in zip(self.names, self.values, strict=True)}

    def to_json(self) -> dict:
        """The ``identified.json`` content (without the provenance record the command adds)."""
        params = {}
        for i, n in enumerate(self.names):
            entry = {"value": float(self.values[i]), "std_error": float(self.std_errors[i])}
            if self.fit is not None:
                entry["std_error_sandwich"] = float(self.fit.std_errors_sandwich[i])
                entry["std_error_white"] = float(self.fit.std_errors_white[i])
            params[n] = entry
        out = {
            "method": self.method,
            "parameters": params,
            "correlation": {
                "names": list(self.names),
                "matrix": [[_num(x) for x in row] for row in self.correlation],
            },
            "covariance_estimator": _COVARIANCE_TEXT[
                self.method
                if self.fit is None
                else ("bootstrap" if self.fit.covariance_method != "sandwich" else "sandwich")
            ],
            "fit": {
                "rmse": self.rmse,
                "relative_error_percent": self.relative_error,
                "samples": int(self.settings["samples"]),
            },
            "validation": self.validation,
            "smoothing": self.smoothing,
            "settings": self.settings,
            "wall_time_s": self.wall_time,
        }
        if self.fit is not None:
            out["fit"].update(
                iterations=self.fit.iterations,
                step_time_s=_num(self.fit.step_time),
                converged=self.fit.converged,
                interrupted=self.fit.interrupted,
                hac_lags=self.fit.lags,
                starts=[
                    {"values": dict(zip(self.names, map(float, v), strict=True)), "rmse": float(r)}
                    for v, r in zip(self.fit.start_values, self.fit.start_rmse, strict=True)
                ],
            )
        if self.idim is not None:
            out["idim"] = {
                "values": dict(zip(self.idim.names, map(float, self.idim.values), strict=True)),
                "std_errors": dict(
                    zip(self.idim.names, map(float, self.idim.std_errors), strict=True)
                ),
                "force_relative_error_percent": float(self.idim.relative_error),
                "rows": int(self.idim.n_samples),
                "settings": self.idim.settings,
            }
        return out


_COVARIANCE_TEXT = {
    "bootstrap": "parametric bootstrap, linearised: the identified loop simulated with the "
    "scenario's noise (noise.state_std) for settings.bootstrap seeds, each replicate's output "
    "deviation mapped to parameters by one Gauss-Newton step; std_error_sandwich (Newey-West) "
    "and std_error_white (s^2 (J^T J)^-1) beside it are too small on closed-loop records with "
    "velocity reversals (docs/identify.md)",
    "sandwich": "sandwich (J^T J)^-1 S (J^T J)^-1, S the Newey-West (Bartlett) long-run "
    "covariance of the scores J_t e_t over fit.hac_lags lags: the closed loop feeds the "
    "measurement noise back, so the residuals are coloured; std_error_white is s^2 (J^T J)^-1",
    "idim": "ordinary least squares s^2 (W^T W)^-1 on the decimated rows",
}


def _num(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def identify(
    record: Record,
    scenario: Scenario | None = None,
    params: Sequence[str] | None = None,
    *,
    method: str = "output_error",
    bounds: Mapping[str, tuple[float, float]] | None = None,
    starts: int = 4,
    max_steps: int = 50,
    smoothing: float | None = None,
    seed: int = 0,
    bootstrap: int = 32,
    validate: Record | None = None,
    idim_options: Mapping | None = None,
    dtype=None,
    log: Callable[[str], None] | None = None,
    check_interrupt: Callable[[], None] | None = None,
) -> Identified:
    """Identify ``params`` of ``scenario``'s plant from ``record``.

    Args:
        record: the recorded run (:func:`jaxftc.records.load` or ``from_arrays``).
        scenario: the plant, its friction model, the controller the record ran under and the
            starting values (default: the default scenario of the linear axis).
        params: scenario names (default :func:`default_params`).
        method: ``"output_error"`` or ``"idim"``.
        bounds: ``{name: (low, high)}``; positive parameters default to ``value / 10 ..
            value * 10``, the others to none.
        starts: output error: starting points solved side by side (the scenario's values
            first, then random ones around them).
        max_steps: output error: the most Levenberg-Marquardt steps.
        smoothing: output error: the friction's ``tanh`` smoothing during the fit (``None``:
            :func:`default_smoothing` of the scenario at the record's sample time).
        seed: the random starts' seed (and the bootstrap's).
        bootstrap: output error: replicates of the parametric bootstrap of the standard
            errors, simulated with the scenario's noise (``noise.state_std``: set it to the
            sensors' levels); 0, or a scenario without noise: the Newey-West sandwich.
        validate: a second record, on which the identified loop's output error is reported.
        idim_options: keyword arguments of :func:`identification.idim.idim` (filter, decimation,
            margin).
        dtype: the simulation's (default the scenario's, float64).
        log, check_interrupt: progress lines; Ctrl-C (see :func:`output_error.fit`).

    Raises:
        ScenarioError: a bad setting or a parameter the record cannot inform, one line.
    """
    import jaxftc
    from tuning.parameters import resolve

    from . import idim as _idim
    from . import output_error as _oe

    t0 = time.perf_counter()
    scenario = scenario or jaxftc.default_scenario("linear_axis")
    if method not in METHODS:
        raise ScenarioError(f"identify.method = {method!r}: must be one of {', '.join(METHODS)}")
    for name, value, low in (("starts", starts, 1), ("max_steps", max_steps, 1)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ScenarioError(f"identify.{name} = {value!r}: must be an integer >= {low}")
    if smoothing is not None and not (isinstance(smoothing, (int, float)) and smoothing > 0):
        raise ScenarioError(
            f"identify.smoothing = {smoothing!r}: must be > 0 (the fit needs a differentiable "
            "friction)"
        )
    names = list(params) if params is not None else default_params(scenario)
    if method == "output_error" and smoothing is None:
        smoothing = default_smoothing(
            scenario.with_overrides({"simulation.sample_time": record.sample_time})
        )
    fit_s = fit_scenario(scenario, record, smoothing if method == "output_error" else None)
    pset = resolve(fit_s, names, bounds, identify=True, field="identify.params")
    settings = {
        "params": list(pset.names),
        "bounds": {p.name: [_num(p.low), _num(p.high)] for p in pset.parameters},
        "samples": record.n,
        "sample_time": record.sample_time,
        "record": record.source,
        "loop": "closed (recorded reference)" if record.closed_loop else "open (recorded input)",
        "seed": seed,
    }
    idim_result = None
    if record.input is not None and _idim_applies(scenario):
        options = dict(idim_options or {})
        try:
            idim_result = _idim.idim(
                record, mass_key=f"plant.{scenario.plant_model.parameters[0].name}", **options
            )
        except ScenarioError:
            if method == "idim":
                raise
    if method == "idim":
        if not _idim_applies(scenario):
            raise ScenarioError(
                f"identify.method = 'idim': fits force = M q'' + Fv q' + Fc sign(q') + offset "
                f"of a one-axis drive (2 states, one inertia); plant {scenario.plant_model.name!r}"
                " is not one (use output_error)"
            )
        if record.input is None:
            raise ScenarioError("identify.method = 'idim': needs the record's input (the force)")
        values, errors, corr = _from_idim(idim_result, pset.names)
        settings.update(idim=idim_result.settings)
        fit = None
        smoothing_used = None
    else:
        loop = fit_loop(fit_s, record, dtype)
        fit = _oe.fit(
            loop,
            pset,
            record.output,
            starts=starts,
            max_steps=max_steps,
            seed=seed,
            noise=(scenario.noise.state_std, scenario.disturbance.std),
            bootstrap=bootstrap,
            log=log,
            check_interrupt=check_interrupt,
        )
        values, errors, corr = fit.values, fit.std_errors, fit.correlation
        settings.update(starts=starts, max_steps=max_steps, bootstrap=bootstrap)
        smoothing_used = fit_s.friction.smoothing
    identified = identified_scenario(scenario, pset, values)
    rmse, rel, simulated = _output_error(identified, record, dtype)
    validation = None
    if validate is not None:
        v_rmse, v_rel, _ = _output_error(identified, validate, dtype)
        validation = {"rmse": v_rmse, "relative_error_percent": v_rel, "source": validate.source}
    return Identified(
        method=method,
        names=pset.names,
        values=np.asarray(values, np.float64),
        std_errors=np.asarray(errors, np.float64),
        correlation=np.asarray(corr, np.float64),
        scenario=identified,
        fit=fit,
        idim=idim_result,
        rmse=rmse,
        relative_error=rel,
        validation=validation,
        smoothing=smoothing_used,
        settings=settings,
        wall_time=time.perf_counter() - t0,
        simulated=simulated,
    )


def _idim_applies(scenario: Scenario) -> bool:
    plant = scenario.plant_model
    return plant.n_states == 2 and len(plant.parameters) == 1


def _from_idim(result, names):
    missing = [n for n in names if n not in result.names]
    if missing:
        raise ScenarioError(
            f"identify.params: {', '.join(missing)} cannot be fitted by idim (it fits "
            f"{', '.join(result.names)})"
        )
    index = [list(result.names).index(n) for n in names]
    return (
        result.values[index],
        result.std_errors[index],
        result.correlation[np.ix_(index, index)],
    )


def identified_scenario(scenario: Scenario, params, values) -> Scenario:
    """``scenario`` with the identified ``values`` of ``params`` (a
    :class:`tuning.parameters.ParameterSet`); a plant parameter is written to ``nominal.*``
    too (the estimators' and the LQR design's model of the plant is the identified plant)."""
    overrides = params.scenario_overrides(scenario, values)
    for name, v in list(overrides.items()):
        if name.startswith("plant."):
            overrides["nominal." + name.split(".", 1)[1]] = v
    return scenario.with_overrides(overrides)


def _output_error(identified: Scenario, record: Record, dtype):
    """RMSE, ``100 ||e|| / ||y||`` and the output of ``identified``'s loop on ``record``."""
    import jax

    from jaxftc import rollout

    loop = fit_loop(fit_scenario(identified, record, None), record, dtype)
    traj, _ = jax.jit(rollout)(loop, jax.random.key(0))
    simulated = np.asarray(traj.output, np.float64)
    e = simulated - record.output
    rel = float(100 * np.linalg.norm(e) / np.linalg.norm(record.output))
    return float(np.sqrt(np.mean(e**2))), rel, simulated
