"""``jaxftc reproduce``: the paper's Figs. 3-6 and its claims as a metrics table.

Every compensator runs on the same scenario and the same noise and disturbance realisation
(one compiled rollout, ``vmap`` over the compensator selector), compensation switched on at
``compensator.switch_on``. The claims of the paper's Figs. 4-6 are then checked on that run
and, to show they are not an accident of one seed, on a sweep of seeds.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from jaxftc.compensators import KINDS

FILES = (
    "fig3_friction_models.png",
    "fig4_friction_estimates.png",
    "fig5_tracking.png",
    "fig6_tracking_zoom.png",
    "trajectories.npz",
    "metrics.md",
    "metrics.json",
)
"""The files ``jaxftc reproduce`` writes in its ``--out``."""


def claims_text(plant) -> dict[str, str]:
    """The paper's claims (Figs. 4-6) in words, with ``plant``'s excursion and its bound."""
    out = {
        "tracking_order": "tracking RMSE over the compensated window: none > model > nlga "
        "(paper Figs. 5-6)",
        "estimate_nlga_below_model": "NLGA friction-estimate RMSE below the model-based "
        "estimate's, both on the NLGA-compensated run (paper Fig. 4)",
    }
    if math.isfinite(plant.excursion_bound):
        out["excursion_below_bound"] = (
            f"max abs {plant.excursion_name} below {plant.excursion_bound:g} "
            f"{plant.excursion_unit} in every loop"
        )
    return out


def _claims(m, plant) -> dict[str, np.ndarray]:
    """Per claim, whether it holds: ``m`` has a leading compensator axis (order of KINDS) and
    maybe a seed axis after it; the result has the seed axis (or none)."""
    i = {k: j for j, k in enumerate(KINDS)}
    tr = np.asarray(m.tracking_rmse)
    nlga = i["nlga"]
    out = {
        "tracking_order": (tr[i["none"]] > tr[i["model"]]) & (tr[i["model"]] > tr[nlga]),
        "estimate_nlga_below_model": np.asarray(m.friction_estimate_rmse[nlga])
        < np.asarray(m.model_friction_estimate_rmse[nlga]),
    }
    if math.isfinite(plant.excursion_bound):
        peak = np.asarray(m.max_abs_excursion_run)
        out["excursion_below_bound"] = np.all(peak < plant.excursion_bound, axis=0)
    return out


def _table(m) -> list[dict]:
    rows = []
    for j, kind in enumerate(KINDS):
        rows.append(
            {
                "compensator": kind,
                "tracking_rmse_before": float(m.tracking_rmse_before[j]),
                "tracking_rmse_after": float(m.tracking_rmse[j]),
                "nlga_estimate_rmse": float(m.friction_estimate_rmse[j]),
                "model_estimate_rmse": float(m.model_friction_estimate_rmse[j]),
                "max_abs_excursion": float(m.max_abs_excursion_run[j]),
                "control_rms": float(m.control_effort[j]),
            }
        )
    return rows


def _formatter(values):
    """Fixed-point format with at least 4 decimals and 3 significant digits for the column's
    largest value (cart-pole: 0.0714; linear axis: 0.0000155)."""
    top = max((abs(v) for v in values if math.isfinite(v) and v != 0), default=1.0)
    decimals = max(4, 2 - math.floor(math.log10(top)))
    return lambda v: f"{v:.{decimals}f}"


def _spread(fmt, value: float) -> str:
    """A std in its column's format, or with two significant digits where that shows 0."""
    text = fmt(value)
    return f"{value:.2g}" if value != 0 and float(text) == 0 else text


def _markdown(rows, sweep, n_seeds, window, switch_on, claims, claims_sweep, plant) -> str:
    y, f, e = plant.output_unit, plant.input_unit, plant.excursion_unit
    out = [
        f"{plant.title}. Compensated window t in [{window[0]:g}, {window[1]:g}) s; 'before' is "
        f"t < {switch_on:g} s (uncompensated in every loop).",
        "",
        f"| compensator | tracking RMSE before [{y}] | tracking RMSE after [{y}] | NLGA estimate "
        f"RMSE [{f}] | model estimate RMSE [{f}] | max abs {plant.excursion_name} [{e}] | "
        f"RMS u [{f}] |",
        "|---|---|---|---|---|---|---|",
    ]
    columns = [k for k in rows[0] if k != "compensator"]
    fmt = {k: _formatter([r[k] for r in rows]) for k in columns}
    for r in rows:
        out.append(f"| {r['compensator']} | " + " | ".join(fmt[k](r[k]) for k in columns) + " |")
    out += [
        "",
        f"Over {n_seeds} seeds (mean ± std; same seeds for every compensator):",
        "",
        f"| compensator | tracking RMSE after [{y}] | NLGA estimate RMSE [{f}] | model estimate "
        f"RMSE [{f}] |",
        "|---|---|---|---|",
    ]
    names = ("tracking_rmse", "nlga_estimate_rmse", "model_estimate_rmse")
    fmt = {k: _formatter([s[f"{k}_mean"] for s in sweep.values()]) for k in names}
    for kind, s in sweep.items():
        cells = [f"{fmt[k](s[f'{k}_mean'])} ± {_spread(fmt[k], s[f'{k}_std'])}" for k in names]
        out.append(f"| {kind} | " + " | ".join(cells) + " |")
    out += ["", "| claim | this seed | seeds of the sweep where it holds |", "|---|---|---|"]
    for name, text in claims_text(plant).items():
        frac = float(np.mean(claims_sweep[name]))
        out.append(
            f"| {text} | {'holds' if claims[name] else 'FAILS'} | "
            f"{int(round(frac * n_seeds))}/{n_seeds} |"
        )
    return "\n".join(out) + "\n"


def _zoom_window(switch_on: float, period: float, duration: float) -> tuple[float, float]:
    """Fig. 6's window: the middle half of the first reference period after the switch-on,
    moved (and shortened) to fit inside the run."""
    start, stop = switch_on + 0.25 * period, switch_on + 0.75 * period
    if stop > duration:
        width = min(0.5 * period, duration - switch_on if duration > switch_on else duration)
        stop, start = duration, max(0.0, duration - width)
    return start, stop


def _failure(trajs, metrics, sweep_m, scenario, n_seeds: int) -> dict | None:
    """Which runs failed (non-finite, or past a divergence limit), or ``None``.

    The four recorded runs are checked as ``jaxftc simulate`` checks its run
    (:func:`jaxftc.run_failure`: when and where); the seed sweep, which records no
    trajectory, by its metrics' ``nonfinite`` and ``diverged`` flags.

    Returns:
        ``{"runs": {compensator: failure}, "sweep": {compensator: [failed seeds]}, "text"}``
        with only the failed entries; ``text`` is one line saying it.
    """
    from jaxftc import run_failure

    runs = {}
    for j, kind in enumerate(KINDS):
        m = _index(metrics, j)
        found = run_failure(trajs[kind], m, scenario)
        if found is not None:
            runs[kind] = found
    seed = scenario.simulation.seed
    failed = np.asarray(sweep_m.nonfinite) | np.asarray(sweep_m.diverged)  # (comp, seed)
    sweep = {
        kind: [seed + int(i) for i in np.flatnonzero(failed[j])]
        for j, kind in enumerate(KINDS)
        if failed[j].any()
    }
    if not runs and not sweep:
        return None
    parts = []
    if runs:
        kind = min(runs, key=lambda k: runs[k]["time_s"])  # the earliest failure
        first = runs[kind]
        parts.append(f"the {kind} run {first['text'].removeprefix('the run ')}")
        if len(runs) > 1:
            parts.append("the " + ", ".join(k for k in runs if k != kind) + " runs failed too")
    if sweep:
        n = sum(len(v) for v in sweep.values())
        which = ", ".join(f"{k} seed {v[0]}" for k, v in sweep.items())
        parts.append(
            f"{n} of {n_seeds * len(KINDS)} runs of the seed sweep failed (non-finite or past "
            f"simulation.state_limit; first: {which})"
        )
    text = "reproduce: " + "; ".join(parts)
    return {"runs": runs, "sweep": sweep, "text": text}


def _index(tree, j: int):
    """Entry ``j`` of every leaf of a tuple of NumPy arrays (a :class:`~jaxftc.Metrics`)."""
    return type(tree)(*(np.asarray(leaf)[j] for leaf in tree))


def run(scenario, out: Path, n_seeds: int = 32, progress=None) -> dict:
    """Run the reproduction and write figures, tables and trajectories to ``out``.

    The result (``metrics.json``) has ``failure``: ``None``, or which runs failed
    (:func:`_failure`); the outputs are written either way.
    """
    import jax
    import jax.numpy as jnp

    from jaxftc.rollout import build, rollout, rollout_metrics

    from . import plots
    from .provenance import record as provenance
    from .provenance import write_json

    say = progress or (lambda msg: None)
    loop = build(scenario)
    selectors = jnp.stack([loop.with_compensator(k).params.compensator for k in KINDS])
    seed = scenario.simulation.seed

    def by_compensator(fn):
        return jax.vmap(lambda s, key: fn(loop.replace(compensator=s), key), (0, None))

    say("simulating the four compensators on one realisation")
    t0 = time.perf_counter()
    traj, metrics = jax.jit(by_compensator(rollout))(selectors, jax.random.key(seed))
    traj = jax.tree.map(np.asarray, traj)
    metrics = jax.tree.map(np.asarray, metrics)
    t1 = time.perf_counter()
    say(f"seed sweep: {n_seeds} seeds x {len(KINDS)} compensators")
    keys = jax.vmap(jax.random.key)(jnp.arange(seed, seed + n_seeds))
    sweep_m = jax.jit(jax.vmap(by_compensator(rollout_metrics), (None, 0)))(selectors, keys)
    sweep_m = jax.tree.map(lambda a: np.moveaxis(np.asarray(a), 0, 1), sweep_m)  # (comp, seed)
    t2 = time.perf_counter()

    out.mkdir(parents=True, exist_ok=True)
    trajs = {k: jax.tree.map(lambda a, j=j: a[j], traj) for j, k in enumerate(KINDS)}
    on = scenario.compensator.switch_on
    window = scenario.window
    plant = scenario.plant_model
    v_max = 7.5 * float(loop.params.friction.stribeck_velocity)  # the Stribeck dip and beyond
    plots.friction_models(
        loop.params.friction,
        out / "fig3_friction_models.png",
        v_max=v_max,
        plant=plant,
        offset=float(loop.params.friction_offset),
    )
    plots.friction_estimates(
        trajs["nlga"], out / "fig4_friction_estimates.png", switch_on=on, unit=plant.input_unit
    )
    plots.tracking(
        {k: trajs[k] for k in ("none", "nlga", "model")},
        on,
        out / "fig5_tracking.png",
        plant=plant,
        title=f"Fig. 5: tracking ({scenario.reference.kind} reference)",
    )
    zoom = _zoom_window(on, scenario.reference.period, scenario.simulation.duration)
    if zoom[0] > on + 0.25 * scenario.reference.period or zoom[1] - zoom[0] < 1e-9:
        say(f"warning: the run is short; Fig. 6 shows t in [{zoom[0]:g}, {zoom[1]:g}] s")
    plots.tracking(
        {k: trajs[k] for k in ("nlga", "model")},
        on,
        out / "fig6_tracking_zoom.png",
        t_range=zoom,
        title=f"Fig. 6: detail, t in [{zoom[0]:g}, {zoom[1]:g}] s",
        plant=plant,
    )
    np.savez_compressed(
        out / "trajectories.npz",
        **{f"{k}/{name}": v for k, tr in trajs.items() for name, v in tr._asdict().items()},
    )

    rows = _table(metrics)
    sweep = {
        kind: {
            "tracking_rmse_mean": float(np.mean(sweep_m.tracking_rmse[j])),
            "tracking_rmse_std": float(np.std(sweep_m.tracking_rmse[j], ddof=1)),
            "nlga_estimate_rmse_mean": float(np.mean(sweep_m.friction_estimate_rmse[j])),
            "nlga_estimate_rmse_std": float(np.std(sweep_m.friction_estimate_rmse[j], ddof=1)),
            "model_estimate_rmse_mean": float(np.mean(sweep_m.model_friction_estimate_rmse[j])),
            "model_estimate_rmse_std": float(
                np.std(sweep_m.model_friction_estimate_rmse[j], ddof=1)
            ),
        }
        for j, kind in enumerate(KINDS)
    }
    claims, claims_sweep = _claims(metrics, plant), _claims(sweep_m, plant)
    md = _markdown(rows, sweep, n_seeds, window, on, claims, claims_sweep, plant)
    texts = claims_text(plant)
    failure = _failure(trajs, metrics, sweep_m, scenario, n_seeds)
    if failure is not None:
        md = f"**Failed**: {failure['text']}.\n\n" + md
    (out / "metrics.md").write_text(md)
    result = provenance(
        scenario,
        seed=seed,
        metrics_window_s=list(window),
        table=rows,
        claims={
            k: {
                "text": texts[k],
                "this_seed": bool(claims[k]),
                "fraction_of_sweep_seeds": float(np.mean(claims_sweep[k])),
            }
            for k in texts
        },
        seed_sweep={"seeds": [seed, seed + n_seeds - 1], "per_compensator": sweep},
        wall_s={"four_compensators": t1 - t0, "seed_sweep": t2 - t1},
        figures=sorted(p.name for p in out.glob("fig*.png")),
        failure=failure,
    )
    write_json(out / "metrics.json", result)
    return result


def main(args) -> int:
    from .commandline import (
        EXIT_FAILED,
        batch_bytes,
        check_memory,
        enable_dtype,
        load_scenario_args,
        output_directory,
        tool_sections,
        trajectory_bytes,
    )

    scenario, _ = load_scenario_args(args, tool_sections())
    if args.seeds < 2:
        from jaxftc.scenario import ScenarioError

        raise ScenarioError(f"--seeds = {args.seeds}: must be >= 2")
    recorded = trajectory_bytes(scenario, loops=len(KINDS))
    check_memory(
        recorded,
        f"the {len(KINDS)} recorded trajectories ({scenario.n_steps:.3g} samples each)",
        "lower simulation.duration or raise simulation.sample_time",
    )
    check_memory(
        recorded + batch_bytes(scenario, args.seeds * len(KINDS)),
        f"the recorded trajectories and the sweep of {args.seeds} seeds",
        "lower --seeds",
    )
    out = output_directory(args.out, "--out", files=FILES)
    enable_dtype(scenario.simulation.dtype)
    result = run(
        scenario,
        out,
        n_seeds=args.seeds,
        progress=lambda m: print(f"jaxftc reproduce: {m}", file=sys.stderr),
    )
    if args.json:
        print(json.dumps(json.loads((out / "metrics.json").read_text()), indent=2))
    else:
        sys.stdout.write((out / "metrics.md").read_text())
    if result["failure"] is not None:
        print(f"jaxftc: failed: {result['failure']['text']} (outputs in {out})", file=sys.stderr)
        return EXIT_FAILED
    if not args.json:
        print(f"figures and tables in {out}", file=sys.stderr)
    return 0
