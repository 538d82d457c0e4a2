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

import json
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
from jaxftc.cli.provenance import atomic_write_bytes, write_json
from jaxftc.plants import stack

from . import grid as grid_mod
from . import objective as obj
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


CHECKPOINT = "checkpoint.json"
"""File of a tuning run's checkpoint in its output directory (:func:`tune`)."""
INPUTS = "config.toml"
"""File of a tuning run's inputs beside its checkpoint (:func:`tune`'s ``inputs``)."""


class TuningFailed(FloatingPointError):
    """The runs failed at the starting values (non-finite or diverged): nothing to tune.

    Attributes:
        failure: ``{"text", ...}`` (as ``tuned.json``'s ``failure``): ``text`` one line saying
            which run failed, when and where.
    """

    def __init__(self, failure: dict[str, Any]):
        super().__init__(failure["text"])
        self.failure = failure


def identity(scenario: Scenario, config: TuningConfig, distribution, output_scenario=None):
    """What makes two tuning runs the same run (a checkpoint resumes only its own run)."""
    dist = distribution if config.distribution else None
    data = {
        "scenario": scenario.to_toml(comments=False),
        "output_scenario": None if output_scenario is None else output_scenario.to_toml(False),
        "settings": config.to_dict(),
        "distribution": None if dist is None else dist.to_dict(),
    }
    return json.loads(json.dumps(data))  # tuples as lists: as read back from the file


def read_checkpoint(out: str | Path, ident: dict | None = None, where: str | None = None):
    """The checkpoint of the tuning run in ``out`` (:data:`CHECKPOINT`), checked to be the run
    ``ident`` (:func:`identity`) when given.

    Raises:
        ScenarioError: one line starting with ``where`` (default ``resume from 'OUT'``): no
            checkpoint there, an unreadable one, or one of another run (naming a difference).
    """
    from jaxftc import ScenarioError

    where = where or f"resume from {str(out)!r}"
    path = Path(out) / CHECKPOINT
    if not path.is_file():
        raise ScenarioError(f"{where}: no tuning run to resume there (no {CHECKPOINT})")
    try:
        data = json.loads(path.read_text())
        if not isinstance(data, dict):
            raise ValueError("not a checkpoint")
        for kind, keys in (
            ("evaluations", ("x", "objective", "gradient")),
            ("grid", ("x", "objective")),
        ):
            entries = data.setdefault(kind, [])
            if not isinstance(entries, list) or not all(
                isinstance(e, dict) and all(_numbers(e.get(k)) for k in keys) for e in entries
            ):
                raise ValueError(f"its {kind} are not lists of numbers")
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise ScenarioError(f"{where}: unreadable {CHECKPOINT} ({e})") from None
    if ident is not None and data.get("identity") != ident:
        theirs = data.get("identity") or {}
        key = next((k for k in ident if theirs.get(k) != ident[k]), "identity")
        detail = ""
        if key == "settings" and isinstance(theirs.get(key), dict):
            diff = [k for k in ident[key] if theirs[key].get(k) != ident[key][k]]
            detail = "".join(
                f" (tuning.{k} = {theirs[key].get(k)!r} there, {ident[key][k]!r} here)"
                for k in diff[:1]
            )
        raise ScenarioError(
            f"{where}: the checkpoint there is of another run: its {key} differs{detail}; "
            "resume with the same settings (or none: the run's own), or start anew without "
            "--resume"
        )
    return data


def _numbers(value) -> bool:
    """A number or a flat list of numbers (what a checkpoint entry holds)."""
    items = value if isinstance(value, list) else [value]
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in items)


def _write_checkpoint(path: Path, data: dict) -> None:
    # Python's JSON keeps every float exactly (repr) and writes NaN/inf as NaN/Infinity.
    atomic_write_bytes(path, (json.dumps(data, allow_nan=True) + "\n").encode())


class _Memo:
    """The expensive calls of a tuning run (objective and gradient per optimiser step, grid
    points), in order, saved to the checkpoint after each; on resume the saved ones are
    replayed instead of computed. The optimiser is deterministic given these values, so the
    replay rebuilds its exact state (Adam's moments, step scale, best iterate) and the resumed
    run continues as the uninterrupted one would."""

    def __init__(self, out: Path | None, ident, saved: dict | None, check_interrupt, inputs):
        self.path = None if out is None else out / CHECKPOINT
        self.inputs = None if out is None or inputs is None else (out / INPUTS, inputs)
        self.check_interrupt = check_interrupt or (lambda: None)
        self.data = {
            "format": 1,
            "identity": ident,
            "evaluations": [],
            "history": [],
            "grid": [],
            "complete": False,
        }
        self.saved = saved or {"evaluations": [], "grid": []}
        self.fresh = False  # whether the last call was computed (not replayed)
        if saved is None and self.path is not None:
            # A new run: an older run's checkpoint there is not this run's (and is replaced
            # when the first step is saved); resumed, it stays until then.
            self.path.unlink(missing_ok=True)

    def save(self) -> None:
        if self.path is None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.inputs is not None:
            atomic_write_bytes(self.inputs[0], self.inputs[1].encode())
            self.inputs = None
        _write_checkpoint(self.path, self.data)

    def call(self, kind: str, x: np.ndarray, compute):
        """``compute(x)`` or its saved value (``kind``: ``evaluations`` or ``grid``)."""
        from jaxftc import ScenarioError

        done, saved = self.data[kind], self.saved.get(kind, [])
        x = np.asarray(x, np.float64)
        if len(done) < len(saved):
            entry = saved[len(done)]
            if not np.array_equal(np.asarray(entry["x"], np.float64), x):
                raise ScenarioError(
                    f"resume: the checkpoint's {kind} {len(done)} was at {entry['x']}, this run "
                    f"asks for {x.tolist()}: another run (or another version); start anew"
                )
            self.fresh = False
        else:
            entry = {"x": x.tolist(), **compute(x)}
            self.fresh = True
        done.append(entry)
        return entry

    def step_done(self, step) -> None:
        """After each optimiser step (and grid point): save, then act on a Ctrl-C."""
        if step is not None:
            self.data["history"].append(
                {
                    "step": step.step,
                    "objective": step.loss,
                    "log_values": np.asarray(step.log_values, np.float64).tolist(),
                    "accepted": step.accepted,
                }
            )
        if self.fresh:
            self.save()
            self.check_interrupt()


def _failed(metrics) -> np.ndarray:
    return np.flatnonzero(np.asarray(metrics.nonfinite) | np.asarray(metrics.diverged))


def _when_and_where(objective, values, loop, keys, index: int, scenario: Scenario) -> str:
    """One line on run ``index`` of a batch: when and where it failed (the run recorded again:
    same draw and noise as in the objective, :func:`tuning.objective.run_metrics`)."""
    from jaxftc import rollout, run_failure
    from jaxftc.distribution import sample

    key = keys[index]
    dtype = loop.params.sample_time.dtype
    one = objective.parameters.apply(loop, jnp.asarray(values, dtype))
    if objective.distribution is not None:
        one, _ = sample(objective.distribution, one, jax.random.fold_in(key, 0))
    traj, metrics = jax.jit(rollout)(one, jax.random.fold_in(key, 1))
    found = run_failure(jax.tree.map(np.asarray, traj), jax.tree.map(np.asarray, metrics), scenario)
    if found is None:
        return "failed (non-finite or past simulation.state_limit)"
    return found["text"].removeprefix("the run ")


def tune(
    scenario: Scenario,
    config: TuningConfig,
    distribution=None,
    out: str | Path | None = None,
    log: Callable[[str], None] | None = _stderr,
    record: dict[str, Any] | None = None,
    output_scenario: Scenario | None = None,
    *,
    resume: bool = False,
    check_interrupt: Callable[[], None] | None = None,
    inputs: str | None = None,
) -> dict[str, Any]:
    """Run steps 1-4 of the module docstring.

    With ``out``, a checkpoint (:data:`CHECKPOINT`: the objective and gradient of every
    optimiser step, the history, the grid points done) is saved after each step and grid
    point; ``resume=True`` replays it, so that an interrupted run continues where it stopped and
    ends as the uninterrupted run would (the same steps, values and outputs).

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
        resume: continue the run checkpointed in ``out`` (which must be this run: the same
            scenario, settings and distribution, else ``ScenarioError``).
        check_interrupt: called after each checkpoint is saved (and between the evaluations);
            raises ``KeyboardInterrupt`` to stop there
            (:class:`jaxftc.cli.commandline.SafeInterrupts`).
        inputs: the run's inputs as TOML, written as :data:`INPUTS` beside the checkpoint when
            its first step is saved (what ``jaxftc tune --resume DIR`` reads).

    Returns:
        The content of ``tuned.json`` (plain Python values). Its ``failure`` is ``None``, or
        ``{"text", ...}`` when runs of the final evaluation failed (non-finite or diverged:
        ``text`` says which, when and where); the outputs are written either way.

    Raises:
        TuningFailed: runs failed at the starting values (``tuned.json`` then has only the
            record and the ``failure``).
    """
    say = log or (lambda _: None)
    check = check_interrupt or (lambda: None)
    dist = distribution if config.distribution else None
    ident = identity(scenario, config, distribution, output_scenario)
    if resume and out is None:
        raise ValueError("resume=True needs the output directory out")
    saved = read_checkpoint(out, ident) if resume else None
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
        check()
    objective = obj.Objective(params, config.weights, dist, config.remat)
    train_loop = build(scenario.with_overrides({"friction.smoothing": smoothing}))
    exact_loop = build(scenario.with_overrides({"friction.smoothing": 0.0}))
    train_keys = obj.run_keys(config.seed, config.batch)
    held_keys = obj.run_keys(config.heldout_root, config.heldout_batch)
    dtype = train_loop.params.sample_time.dtype
    timing: dict[str, float] = {}
    # Validated and built: from here on the output directory is written.
    memo = _Memo(None if out is None else Path(out), ident, saved, check, inputs)
    batches = {
        "training_smooth": ("training", train_loop, train_keys, config.seed, "smooth friction"),
        "training_exact": ("training", exact_loop, train_keys, config.seed, "exact friction"),
        "heldout_exact": ("held-out", exact_loop, held_keys, config.heldout_root, "exact friction"),
    }

    def failure_text(where, which, values, failed, runs):
        name, loop, keys, root, friction = batches[where]
        i = int(failed[0])
        text = _when_and_where(objective, values, loop, keys, i, scenario)
        return (
            f"{name} run {i} (root seed {root}, {friction}) with the {which} values "
            f"{_values_text(params, values)}: the run {text}; {len(failed)} of {runs} {name} "
            "runs failed there"
        )

    # 1. optimise
    say(
        f"tuning {', '.join(params.names)}: batch {config.batch} x "
        f"{scenario.simulation.duration:g} s, objective window {list(scenario.window)} s, "
        f"smoothing {smoothing:g} {velocity_unit(scenario)}, "
        f"{'runs drawn from the distribution' if dist is not None else 'fixed scenario'}"
        + (f"; {_resuming_text(out, saved)}" if saved else "")
    )
    t_start = time.perf_counter()
    last = [t_start]

    def compute_value_and_grad(z):
        j, g = obj.value_and_grad(jnp.asarray(z, dtype), objective, train_loop, train_keys)
        return {"objective": float(j), "gradient": np.asarray(g, np.float64).tolist()}

    def value_and_grad(z):
        entry = memo.call("evaluations", z, compute_value_and_grad)
        return entry["objective"], np.asarray(entry["gradient"], np.float64)

    def progress(s):
        now = time.perf_counter()
        pairs = zip(params.labels, np.exp(s.log_values), strict=True)
        values = "  ".join(f"{lab} {v:.5g}" for lab, v in pairs)
        flag = "" if s.accepted else "  (rejected: non-finite)"
        say(
            f"step {s.step:4d}/{config.steps}  J {s.loss:.6g}  {values}  "
            f"|g| {s.grad_norm:.3g}  [{now - last[0]:.1f} s]{flag}"
            + ("" if memo.fresh else "  (saved)")
        )
        last[0] = now
        memo.step_done(s)

    try:
        result = minimize(
            value_and_grad,
            np.log(params.initial),
            params.log_lower,
            params.log_upper,
            config,
            progress,
        )
    except FloatingPointError as e:  # the objective at the starting values
        failure = _start_failure(e, objective, params, batches, failure_text)
        if out is not None:
            Path(out).mkdir(parents=True, exist_ok=True)
            report = dict(record or {})
            report.update({"tuned": None, "failure": failure, "settings": config.to_dict()})
            report["files"] = {"json": "tuned.json", "checkpoint": CHECKPOINT}
            write_json(Path(out) / "tuned.json", report)
        raise TuningFailed(failure) from None
    timing["optimise_s"] = time.perf_counter() - t_start
    initial = params.initial
    tuned = np.exp(result.log_values)
    say(f"stopped after {result.history[-1].step} steps: {result.reason}")

    # 2. grid check, on the training objective
    grid_record = None
    grid = None
    if config.grid:
        t0 = time.perf_counter()

        def compute_grid_loss(values):
            j, _ = obj.evaluate(objective, jnp.asarray(values, dtype), train_loop, train_keys)
            return {"objective": float(j)}

        def grid_loss(values):
            return memo.call("grid", values, compute_grid_loss)["objective"]

        def grid_progress(done, total, j):
            if done == 1 or done == total or done % max(1, total // 10) == 0:
                say(f"grid {done}/{total}  J {j:.6g}  [{time.perf_counter() - t0:.1f} s]")
            memo.step_done(None)

        try:
            grid = grid_mod.search(grid_loss, params, config.grid, tuned, grid_progress)
        except FloatingPointError as e:  # every grid point has a failed run: no check
            say(f"grid: {e}; no check of the tuned values against the grid")
            grid_record = {"failed": str(e), "points": config.grid ** min(2, len(params.names))}
        timing["grid_s"] = time.perf_counter() - t0
    # The result is the best point evaluated on the training objective: the optimiser's, or
    # the grid's where that is lower (a step budget can stop the optimiser short of it).
    gradient_values = tuned
    chosen = "gradient"
    if grid is not None and grid.best_loss < result.loss:
        chosen = "grid"
        tuned = np.asarray(grid.best_values, np.float64)
        say(
            f"kept the grid's best point: training J {grid.best_loss:.6g} against the "
            f"optimiser's {result.loss:.6g}"
        )

    # 3. honest evaluation (held-out runs)
    t0 = time.perf_counter()

    def evaluate(values, loop, keys):
        _, metrics = obj.evaluate(objective, jnp.asarray(values, dtype), loop, keys)
        check()
        return jax.tree.map(np.asarray, metrics)

    runs = {}
    for where, (_, loop, keys, _, _) in batches.items():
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
    failure = None
    failed_runs = {
        f"{where} {which}": _failed(m) for where, pair in runs.items() for which, m in pair.items()
    }
    failed_runs = {k: v for k, v in failed_runs.items() if len(v)}
    if failed_runs:  # the tuned values first, held-out first: what the result is judged on
        order = [f"{w} {which}" for which in ("tuned", "initial") for w in reversed(batches)]
        first = next(k for k in order if k in failed_runs)
        where, which = first.split()
        values = tuned if which == "tuned" else initial
        text = failure_text(where, which, values, failed_runs[first], len(batches[where][2]))
        others = [f"{k}: {len(v)}" for k, v in failed_runs.items() if k != first]
        if others:
            text += " (failed runs elsewhere: " + ", ".join(others) + ")"
        failure = {
            "text": "tune: " + text,
            "failed_runs": {k: [int(i) for i in v] for k, v in failed_runs.items()},
        }
        say(f"failed: {text}")
    timing["evaluate_s"] = time.perf_counter() - t0
    h = evaluation["heldout_exact"]
    force_unit = scenario.plant_model.input_unit
    say(
        f"held-out ({config.heldout_batch} runs, exact friction): friction-estimate RMS "
        f"{h['initial']['friction_estimate_rms']:.4g} {force_unit} (initial) -> "
        f"{h['tuned']['friction_estimate_rms']:.4g} {force_unit} (tuned), "
        f"{h['friction_estimate_rms_reduction_percent']:.1f} % lower"
    )

    if grid is not None:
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

    chosen_record = {
        "from": chosen,
        "training_objective": result.loss if chosen == "gradient" else grid.best_loss,
        "gradient": params.as_dict(gradient_values),
        "gradient_training_objective": result.loss,
    }
    if chosen == "grid":
        chosen_record["gradient_heldout_exact"] = obj.summary(
            objective, evaluate(gradient_values, exact_loop, held_keys)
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
            "failure": failure,
            "grid": grid_record,
            "chosen": chosen_record,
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
            "resumed": bool(saved),
            "timing_s": timing,
        }
    )
    if out is not None:
        from . import plots  # matplotlib: imported when a figure is drawn

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        files = {
            "json": "tuned.json",
            "loss_curve": "loss_curve.png",
            "scenario": "tuned.toml",
            "checkpoint": CHECKPOINT,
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
        memo.data["complete"] = True
        memo.save()
    return report


def _resuming_text(out, saved: dict) -> str:
    """Where a resumed run starts: the steps (numbered 0, the start, on) and grid points that
    its checkpoint holds, replayed instead of computed."""
    steps, grid = len(saved["evaluations"]), len(saved.get("grid", []))
    text = f"resuming {out}: " + (f"steps 0 to {steps - 1} saved" if steps else "no step saved")
    return text + (f", and {grid} grid points" if grid else "")


def _values_text(params: ParameterSet, values) -> str:
    return "(" + ", ".join(f"{k} = {v:.5g}" for k, v in params.as_dict(values).items()) + ")"


def _start_failure(error, objective, params, batches, failure_text) -> dict[str, Any]:
    """Why the objective at the starting values is not a number to descend from: runs that
    failed (when and where), or a non-finite gradient.

    Raises:
        ScenarioError: the objective is 0 there (nothing to tune: the chosen terms vanish).
    """
    from jaxftc import ScenarioError

    _, loop, keys, _, _ = batches["training_smooth"]
    values = jnp.asarray(params.initial, loop.params.sample_time.dtype)
    j, metrics = obj.evaluate(objective, values, loop, keys)
    failed = _failed(jax.tree.map(np.asarray, metrics))
    if len(failed):
        text = failure_text("training_smooth", "starting", params.initial, failed, len(keys))
        return {"text": "tune: " + text + "; nothing to tune", "failed_runs": failed.tolist()}
    if np.isfinite(float(j)) and float(j) <= 0:
        raise ScenarioError(
            f"tuning.objective = {dict(zip(TERMS, objective.weights, strict=True))}: the "
            f"objective is {float(j)!r} at the starting values {_values_text(params, values)}: "
            "nothing to tune (its terms vanish on these runs); weigh another term"
        )
    return {"text": f"tune: {error}", "failed_runs": []}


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
