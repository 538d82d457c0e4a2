"""``jaxftc reproduce``: the paper's Figs. 3-6 and its claims as a metrics table.

Every compensator runs on the same scenario and the same noise and disturbance realisation
(one compiled rollout, ``vmap`` over the compensator selector), compensation switched on at
``compensator.switch_on``. The claims of the paper's Figs. 4-6 are then checked on that run
and, to show they are not an accident of one seed, on a sweep of seeds.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from .compensators import KINDS

CLAIMS = {
    "tracking_order": "tracking RMSE over the compensated window: none > model > nlga "
    "(paper Figs. 5-6)",
    "estimate_nlga_below_model": "NLGA friction-estimate RMSE below the model-based "
    "estimate's, both on the NLGA-compensated run (paper Fig. 4)",
    "angle_below_0.2": "max abs theta below 0.2 rad in every loop",
}


def _claims(m) -> dict[str, np.ndarray]:
    """Per claim, whether it holds: ``m`` has a leading compensator axis (order of KINDS) and
    maybe a seed axis after it; the result has the seed axis (or none)."""
    i = {k: j for j, k in enumerate(KINDS)}
    tr = np.asarray(m.tracking_rmse)
    nlga = i["nlga"]
    return {
        "tracking_order": (tr[i["none"]] > tr[i["model"]]) & (tr[i["model"]] > tr[nlga]),
        "estimate_nlga_below_model": np.asarray(m.friction_estimate_rmse[nlga])
        < np.asarray(m.model_friction_estimate_rmse[nlga]),
        "angle_below_0.2": np.all(np.asarray(m.max_abs_angle_run) < 0.2, axis=0),
    }


def _table(m) -> list[dict]:
    rows = []
    for j, kind in enumerate(KINDS):
        rows.append(
            {
                "compensator": kind,
                "tracking_rmse_before_m": float(m.tracking_rmse_before[j]),
                "tracking_rmse_after_m": float(m.tracking_rmse[j]),
                "nlga_estimate_rmse_N": float(m.friction_estimate_rmse[j]),
                "model_estimate_rmse_N": float(m.model_friction_estimate_rmse[j]),
                "max_abs_angle_rad": float(m.max_abs_angle_run[j]),
                "control_rms_N": float(m.control_effort[j]),
            }
        )
    return rows


def _markdown(rows, sweep, n_seeds, window, switch_on, claims, claims_sweep) -> str:
    out = [
        f"Compensated window t in [{window[0]:g}, {window[1]:g}) s; 'before' is t < "
        f"{switch_on:g} s (uncompensated in every loop).",
        "",
        "| compensator | tracking RMSE before [m] | tracking RMSE after [m] | NLGA estimate "
        "RMSE [N] | model estimate RMSE [N] | max abs theta [rad] | RMS u [N] |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        out.append(
            f"| {r['compensator']} | {r['tracking_rmse_before_m']:.4f} | "
            f"{r['tracking_rmse_after_m']:.4f} | {r['nlga_estimate_rmse_N']:.4f} | "
            f"{r['model_estimate_rmse_N']:.4f} | {r['max_abs_angle_rad']:.4f} | "
            f"{r['control_rms_N']:.4f} |"
        )
    out += [
        "",
        f"Over {n_seeds} seeds (mean ± std; same seeds for every compensator):",
        "",
        "| compensator | tracking RMSE after [m] | NLGA estimate RMSE [N] | model estimate "
        "RMSE [N] |",
        "|---|---|---|---|",
    ]
    for kind, s in sweep.items():
        out.append(
            f"| {kind} | {s['tracking_rmse_mean']:.4f} ± {s['tracking_rmse_std']:.4f} | "
            f"{s['nlga_estimate_rmse_mean']:.4f} ± {s['nlga_estimate_rmse_std']:.4f} | "
            f"{s['model_estimate_rmse_mean']:.4f} ± {s['model_estimate_rmse_std']:.4f} |"
        )
    out += ["", "| claim | this seed | seeds of the sweep where it holds |", "|---|---|---|"]
    for name, text in CLAIMS.items():
        frac = float(np.mean(claims_sweep[name]))
        out.append(
            f"| {text} | {'holds' if claims[name] else 'FAILS'} | "
            f"{int(round(frac * n_seeds))}/{n_seeds} |"
        )
    return "\n".join(out) + "\n"


def run(scenario, out: Path, n_seeds: int = 32, progress=None) -> dict:
    """Run the reproduction and write figures, tables and trajectories to ``out``."""
    import jax
    import jax.numpy as jnp

    from . import plots
    from .cli import provenance
    from .provenance import write_json
    from .rollout import build, rollout, rollout_metrics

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
    plots.friction_models(loop.params.friction, out / "fig3_friction_models.png")
    plots.friction_estimates(trajs["nlga"], out / "fig4_friction_estimates.png")
    plots.tracking({k: trajs[k] for k in ("none", "nlga", "model")}, on, out / "fig5_tracking.png")
    zoom = (on + 0.25 * scenario.reference.period, on + 0.75 * scenario.reference.period)
    plots.tracking(
        {k: trajs[k] for k in ("nlga", "model")},
        on,
        out / "fig6_tracking_zoom.png",
        t_range=zoom,
        title=f"Fig. 6: detail, t in [{zoom[0]:g}, {zoom[1]:g}] s",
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
    claims, claims_sweep = _claims(metrics), _claims(sweep_m)
    md = _markdown(rows, sweep, n_seeds, window, on, claims, claims_sweep)
    (out / "metrics.md").write_text(md)
    result = provenance(
        scenario,
        seed=seed,
        metrics_window_s=list(window),
        table=rows,
        claims={
            k: {
                "text": CLAIMS[k],
                "this_seed": bool(claims[k]),
                "fraction_of_sweep_seeds": float(np.mean(claims_sweep[k])),
            }
            for k in CLAIMS
        },
        seed_sweep={"seeds": [seed, seed + n_seeds - 1], "per_compensator": sweep},
        wall_s={"four_compensators": t1 - t0, "seed_sweep": t2 - t1},
        figures=sorted(p.name for p in out.glob("fig*.png")),
    )
    write_json(out / "metrics.json", result)
    return result


def main(args) -> int:
    from .cli import TOOL_SECTIONS, enable_dtype, load_scenario_args

    scenario, _ = load_scenario_args(args, TOOL_SECTIONS)
    if args.seeds < 2:
        from .scenario import ScenarioError

        raise ScenarioError(f"--seeds = {args.seeds}: must be >= 2")
    enable_dtype(scenario.simulation.dtype)
    out = Path(args.out)
    run(
        scenario,
        out,
        n_seeds=args.seeds,
        progress=lambda m: print(f"jaxftc reproduce: {m}", file=sys.stderr),
    )
    if args.json:
        print(json.dumps(json.loads((out / "metrics.json").read_text()), indent=2))
    else:
        sys.stdout.write((out / "metrics.md").read_text())
        print(f"figures and tables in {out}", file=sys.stderr)
    return 0
