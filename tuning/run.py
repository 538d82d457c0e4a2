"""A complete tuning run: optimise, evaluate honestly, check on a grid, write the outputs.

1. Optimise the objective (:mod:`tuning.objective`) on the training batch with the smooth
   friction surrogate ``sign(v) -> tanh(v / eps)`` (:mod:`tuning.optimize`).
2. Evaluate the initial (the scenario's: the paper's ``beta = 12``, ``lambda = 8.8`` by default)
   and the tuned values with the *exact* friction (``smoothing = 0``) on the training batch and
   on a held-out batch from another root seed (other scenario draws and noise).
3. Grid search the same (training, smooth) objective over the first two parameters' bounds:
   the tuned objective should be within 2 % of the grid's best point (or below it).
4. Write ``tuned.json``, ``loss_curve.png``, ``landscape.png`` and ``tuned.toml`` (the scenario
   with the tuned values, exact friction, which ``jaxftc simulate --config`` reads).

Why ``eps = 1e-3 m/s`` by default on the cart-pole (measured by ``python -m tuning.smoothing``;
:func:`default_smoothing` gives the rule for any plant): it must be
small against the velocities where the friction changes shape (the Stribeck velocity
``vs = 0.02 m/s``, which is also the sawtooth's cart speed), so that the surrogate is the real
friction outside a narrow band around ``v = 0``; and not so small that the slope ``Fs / eps`` at
``v = 0`` is too stiff for RK4 at 1 ms (the cart's velocity time constant ``M eps / Fs`` is
2.75 ms at 1e-3 and 0.275 ms at 1e-4, past RK4's stability limit ``h / tau = 2.78``): there the
surrogate chatters like the exact sign and the objective becomes rough (at 1e-4 the gradient
and central differences with a 0.1 % step in log space disagree by a factor of 18; at 1e-3 by
6e-4; with the exact sign the gradient is meaningless). The bias of the surrogate is measured,
not assumed: the exact-friction evaluation is reported next to the smooth objective.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxftc import Scenario, build
from jaxftc.plants.base import stack
from jaxftc.provenance import atomic_write_bytes, write_json

from . import grid as grid_mod
from . import objective as obj
from . import plots
from .config import TERMS, TuningConfig
from .optimize import Result, minimize
from .parameters import ParameterSet, resolve

GRID_TOLERANCE = 0.02
"""The tuned objective must be within 2 % of the grid's best point."""


def velocity_unit(scenario: Scenario) -> str:
    """Unit of the plant's sliding velocity (the friction surrogate's ``eps``)."""
    plant = scenario.plant_model
    return plant.states[plant.velocity_index].unit


EFFORT_SHARE = 0.1
"""Default control-effort weight when a controller weight is tuned: the effort term is this
fraction of the rest of the objective at the starting gains (see :func:`effort_weight`)."""


def effort_weight(scenario: Scenario, distribution, config: TuningConfig, smoothing: float):
    """The ``control_effort`` weight ``w`` with ``w E[u^2] = EFFORT_SHARE J0``, ``J0`` the
    objective of ``config``'s weights at the scenario's gains, on the training batch with the
    training surrogate (what ``jaxftc tune`` adds when it tunes a controller weight and the
    objective has no effort term)."""
    params = resolve(scenario, ["filter.forgetting_factor"])
    loop = build(scenario.with_overrides({"friction.smoothing": smoothing}))
    objective = obj.Objective(params, config.weights, distribution, remat=False)
    keys = obj.run_keys(config.seed, config.batch)
    j0, m = obj.evaluate(objective, jnp.asarray(params.initial), loop, keys)
    effort = float(np.mean(np.asarray(m.control_effort) ** 2))
    return EFFORT_SHARE * float(j0) / effort


def default_smoothing(scenario: Scenario) -> float:
    """The friction surrogate's ``eps`` when ``tuning.smoothing`` is not set.

    ``vs / 20`` (the surrogate is the real friction outside a narrow band around ``v = 0``:
    ``1e-3 m/s`` on the cart-pole), raised where needed so that RK4 stays stable on the
    surrogate's slope ``Fs / eps`` at ``v = 0``: the sliding velocity then relaxes at the rate
    ``g_v Fs / eps`` (``g_v`` the velocity entry of the input field at the equilibrium), and
    RK4 with step ``h`` needs ``h g_v Fs / eps < 2.78``; the rule keeps a factor 2 below it.
    """
    plant = scenario.plant_model
    nominal = plant.params(scenario.nominal)
    x0, _ = plant.equilibrium(nominal)
    g_v = abs(float(stack(plant.input_field(tuple(x0), nominal))[plant.velocity_index]))
    fr = scenario.friction
    h = scenario.simulation.sample_time / scenario.simulation.substeps
    stiff = 2.0 * h * g_v * max(fr.static, fr.coulomb) / 2.78
    return float(max(fr.stribeck_velocity / 20.0, stiff))


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def tune(
    scenario: Scenario,
    config: TuningConfig,
    distribution=None,
    out: str | Path | None = None,
    log: Callable[[str], None] | None = _stderr,
    record: dict[str, Any] | None = None,
    output_scenario: Scenario | None = None,
) -> dict[str, Any]:
    """Run steps 1-4 of the module docstring.

    Args:
        scenario: validated scenario (its friction smoothing is replaced: ``config.smoothing``
            for training, 0 for evaluation).
        config: validated settings.
        distribution: a :class:`jaxftc.distribution.Distribution` (``None``: runs differ
            only by their noise and disturbance).
        out: output directory (created); ``None`` writes nothing.
        log: progress sink (one line per call); ``None`` for silence.
        record: extra entries for ``tuned.json`` (provenance).
        output_scenario: the scenario ``tuned.toml`` writes with the tuned values (default
            ``scenario``; the CLI passes the scenario as given, before the Monte Carlo
            horizon settings are applied, so that ``jaxftc simulate`` runs it as before).

    Returns:
        The content of ``tuned.json`` (plain Python values).
    """
    say = log or (lambda _: None)
    dist = distribution if config.distribution else None
    bounds = {n: (lo, hi) for n, lo, hi in config.bounds}
    params = resolve(scenario, config.params, bounds, config.bound_factor, dist)
    controller = [n for n in params.names if n.startswith("controller.")]
    smoothing = default_smoothing(scenario) if config.smoothing is None else config.smoothing
    if controller and dict(zip(TERMS, config.weights, strict=True))["control_effort"] == 0:
        # Without a price on u the tuner would raise the feedback gains until u saturates.
        weight = effort_weight(scenario, dist, config, smoothing)
        config = replace(config, objective=(*config.objective, ("control_effort", weight)))
        say(
            f"tuning {', '.join(controller)}: control_effort weight {weight:.4g} added (the "
            f"effort term {EFFORT_SHARE:g} of the objective at the starting gains)"
        )
    objective = obj.Objective(params, config.weights, dist, config.remat)
    train_loop = build(scenario.with_overrides({"friction.smoothing": smoothing}))
    exact_loop = build(scenario.with_overrides({"friction.smoothing": 0.0}))
    train_keys = obj.run_keys(config.seed, config.batch)
    held_keys = obj.run_keys(config.heldout_root, config.heldout_batch)
    dtype = train_loop.params.sample_time.dtype
    timing: dict[str, float] = {}

    # 1. optimise
    say(
        f"tuning {', '.join(params.names)}: batch {config.batch} x "
        f"{scenario.simulation.duration:g} s, objective window {list(scenario.window)} s, "
        f"smoothing {smoothing:g} {velocity_unit(scenario)}, "
        f"{'distribution' if dist is not None else 'fixed scenario'}"
    )
    t_start = time.perf_counter()
    last = [t_start]

    def value_and_grad(z):
        return obj.value_and_grad(jnp.asarray(z, dtype), objective, train_loop, train_keys)

    def progress(s):
        now = time.perf_counter()
        pairs = zip(params.labels, np.exp(s.log_values), strict=True)
        values = "  ".join(f"{lab} {v:.5g}" for lab, v in pairs)
        flag = "" if s.accepted else "  (rejected: non-finite)"
        say(
            f"step {s.step:4d}/{config.steps}  J {s.loss:.6g}  {values}  "
            f"|g| {s.grad_norm:.3g}  [{now - last[0]:.1f} s]{flag}"
        )
        last[0] = now

    result = minimize(
        value_and_grad,
        np.log(params.initial),
        params.log_lower,
        params.log_upper,
        config,
        progress,
    )
    timing["optimise_s"] = time.perf_counter() - t_start
    initial = params.initial
    tuned = np.exp(result.log_values)
    say(f"stopped after {result.history[-1].step} steps: {result.reason}")

    # 2. honest evaluation
    t0 = time.perf_counter()

    def evaluate(values, loop, keys):
        _, metrics = obj.evaluate(objective, jnp.asarray(values, dtype), loop, keys)
        return jax.tree.map(np.asarray, metrics)

    runs = {}
    for where, loop, keys in (
        ("training_smooth", train_loop, train_keys),
        ("training_exact", exact_loop, train_keys),
        ("heldout_exact", exact_loop, held_keys),
    ):
        runs[where] = {
            "initial": evaluate(initial, loop, keys),
            "tuned": evaluate(tuned, loop, keys),
        }
    evaluation = {
        where: {which: obj.summary(objective, m) for which, m in pair.items()}
        for where, pair in runs.items()
    }
    for pair in evaluation.values():
        pair["objective_reduction_percent"] = _reduction(
            pair["initial"]["objective"], pair["tuned"]["objective"]
        )
        pair["friction_estimate_rms_reduction_percent"] = _reduction(
            pair["initial"]["friction_estimate_rms"], pair["tuned"]["friction_estimate_rms"]
        )
    evaluation["heldout_exact"]["paired"] = _paired(
        runs["heldout_exact"]["initial"].friction_estimate_rmse,
        runs["heldout_exact"]["tuned"].friction_estimate_rmse,
    )
    timing["evaluate_s"] = time.perf_counter() - t0
    h = evaluation["heldout_exact"]
    force_unit = scenario.plant_model.input_unit
    say(
        f"held-out ({config.heldout_batch} runs, exact friction): friction-estimate RMS "
        f"{h['initial']['friction_estimate_rms']:.4g} {force_unit} (initial) -> "
        f"{h['tuned']['friction_estimate_rms']:.4g} {force_unit} (tuned), "
        f"{h['friction_estimate_rms_reduction_percent']:.1f} % lower"
    )

    # 3. grid check
    grid_record = None
    grid = None
    if config.grid:
        t0 = time.perf_counter()

        def grid_loss(values):
            j, _ = obj.evaluate(objective, jnp.asarray(values, dtype), train_loop, train_keys)
            return float(j)

        def grid_progress(done, total, j):
            if done == 1 or done == total or done % max(1, total // 10) == 0:
                say(f"grid {done}/{total}  J {j:.6g}  [{time.perf_counter() - t0:.1f} s]")

        grid = grid_mod.search(grid_loss, params, config.grid, tuned, grid_progress)
        timing["grid_s"] = time.perf_counter() - t0
        gap = (result.loss - grid.best_loss) / grid.best_loss
        grid_record = {
            "parameters": list(grid.names),
            "axes": [a.tolist() for a in grid.axes],
            "objective": grid.loss.tolist(),
            "best": params.as_dict(grid.best_values),
            "best_objective": grid.best_loss,
            "tuned_objective": result.loss,
            "tuned_minus_best_percent": 100.0 * gap,
            "tuned_within_2_percent": bool(gap <= GRID_TOLERANCE),
            "heldout_exact_at_best": obj.summary(
                objective, evaluate(grid.best_values, exact_loop, held_keys)
            ),
        }
        say(
            f"grid best J {grid.best_loss:.6g} at "
            + ", ".join(f"{k} {v:.4g}" for k, v in grid_record["best"].items())
            + f"; tuned J {result.loss:.6g} ({100 * gap:+.2f} %)"
        )

    report: dict[str, Any] = dict(record or {})
    report.update(
        {
            "tuned": params.as_dict(tuned),
            "initial": params.as_dict(initial),
            "bounds": {p.name: [p.low, p.high] for p in params.parameters},
            "objective": {
                "weights": dict(zip(TERMS, config.weights, strict=True)),
                "window_s": list(scenario.window),
                "definition": "sum of weight x batch mean of per-run mean square over the window",
            },
            "evaluation": evaluation,
            "grid": grid_record,
            "optimisation": _optimisation(result, params),
            "settings": config.to_dict(),
            "friction_smoothing": {
                "training": smoothing,
                "evaluation": 0.0,
                "unit": velocity_unit(scenario),
            },
            "distribution": None if dist is None else dist.to_dict(),
            "seeds": {
                "training": {"root_seed": config.seed, "runs": [0, config.batch - 1]},
                "heldout": {
                    "root_seed": config.heldout_root,
                    "runs": [0, config.heldout_batch - 1],
                },
                "derivation": "run i of root seed S (as jaxftc montecarlo): key_i = "
                "fold_in(key(S), i); scenario draw from fold_in(key_i, 0), noise and "
                "disturbance from fold_in(key_i, 1)",
            },
            "horizon": {
                "duration_s": scenario.simulation.duration,
                "sample_time_s": scenario.simulation.sample_time,
                "steps_per_run": scenario.n_steps,
            },
            "timing_s": timing,
        }
    )
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        files = {
            "json": "tuned.json",
            "loss_curve": "loss_curve.png",
            "scenario": "tuned.toml",
        }
        plots.loss_curve(
            result,
            out / files["loss_curve"],
            {
                "baseline": evaluation["heldout_exact"]["initial"]["objective"],
                "tuned": evaluation["heldout_exact"]["tuned"]["objective"],
            },
        )
        if grid is not None:
            files["landscape"] = "landscape.png"
            plots.landscape(grid, params, result, out / files["landscape"], initial)
        base = scenario if output_scenario is None else output_scenario
        atomic_write_bytes(out / files["scenario"], tuned_toml(base, params, tuned).encode())
        report["files"] = files
        write_json(out / files["json"], report)
    return report


def tuned_toml(scenario: Scenario, params: ParameterSet, values) -> str:
    """The scenario with the tuned values, as TOML that ``jaxftc simulate --config`` reads."""
    tuned = scenario.with_overrides(params.scenario_overrides(scenario, values))
    head = ["# Scenario tuned by `jaxftc tune` (see tuned.json next to this file):"]
    head += [f"#   {n} = {v!r}" for n, v in params.as_dict(values).items()]
    return "\n".join(head) + "\n\n" + tuned.to_toml()


def _reduction(before: float, after: float) -> float:
    return 100.0 * (before - after) / before


def _paired(before: np.ndarray, after: np.ndarray) -> dict[str, float]:
    """Per-run comparison (same runs): mean difference with its standard error."""
    d = np.asarray(before) - np.asarray(after)
    n = d.size
    se = float(np.std(d, ddof=1) / np.sqrt(n)) if n > 1 else float("nan")
    return {
        "runs": int(n),
        "runs_improved": int(np.sum(d > 0)),
        "mean_rmse_reduction_N": float(np.mean(d)),
        "standard_error_N": se,
    }


def _optimisation(result: Result, params: ParameterSet) -> dict[str, Any]:
    return {
        "steps_taken": result.history[-1].step,
        "converged": result.converged,
        "reason": result.reason,
        "initial_objective": result.initial_loss,
        "tuned_objective": result.loss,
        "history": [
            {
                "step": s.step,
                "objective": s.loss,
                "values": params.as_dict(np.exp(s.log_values)),
                "grad_norm_relative": s.grad_norm,
                "projected_grad_norm_relative": s.projected_grad_norm,
                "accepted": s.accepted,
            }
            for s in result.history
        ],
    }
