"""From the held-out Monte Carlo runs to ``leaderboard.md/.json/.csv`` and the plots.

Per plant, estimator and gains (default, tuned), over the held-out runs (failed runs left out
of the metric statistics and counted in the failure rate):

- tracking RMSE (mean with its 95 % interval, and the 95th percentile over runs);
- friction-estimate RMSE of the estimate the compensator applies (``none``: 0, so the RMS of
  the friction itself; ``oracle``: 0);
- control effort: RMS of ``u``, and its total variation ``sum |u_k - u_(k-1)|`` over the window
  (chattering costs actuators);
- failure rate with its Wilson interval;
- the friction-ageing slope: d(tracking RMSE) / d(friction scale), least squares over the runs'
  drawn friction scale (``montecarlo``'s ageing analysis), with its interval;
- the paired difference against ``nlga`` with the same gains (default or tuned) on the same
  runs: mean of ``metric(estimator) - metric(nlga)``, with a 95 % BCa bootstrap interval
  (``scipy.stats.bootstrap``, 2000 resamples, fixed seed).
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any

import numpy as np

from jaxftc.cli.provenance import atomic_write_bytes, write_json

from .config import REFERENCES, CompareConfig

METRICS = {
    "tracking_rmse": "tracking RMSE",
    "compensator_estimate_rmse": "friction-estimate RMSE",
    "control_effort": "RMS u",
    "control_variation": "TV u",
}
PAIRED = ("tracking_rmse", "compensator_estimate_rmse")
BOOTSTRAP_RESAMPLES = 2000


def _runs(directory: Path) -> dict[str, np.ndarray]:
    from montecarlo.report import read_csv

    return read_csv(directory / "runs.csv")


def bootstrap_mean(d: np.ndarray, seed: int = 0) -> tuple[float, float]:
    """95 % BCa bootstrap interval of the mean of ``d`` (``(nan, nan)`` below 3 values)."""
    from scipy import stats

    d = np.asarray(d, np.float64)
    if d.size < 3 or np.ptp(d) == 0:
        m = float(d.mean()) if d.size else math.nan
        return (m, m)
    res = stats.bootstrap(
        (d,),
        np.mean,
        n_resamples=BOOTSTRAP_RESAMPLES,
        confidence_level=0.95,
        method="BCa",
        rng=np.random.default_rng(seed),
    )
    return (float(res.confidence_interval.low), float(res.confidence_interval.high))


def _entry(runs: dict, kind: str, summary: dict) -> tuple[dict[str, Any], np.ndarray]:
    from montecarlo import stats

    ok = runs[f"{kind}.status"] == "ok"
    n = ok.size
    entry: dict[str, Any] = {"runs": int(n), "failed": int(n - ok.sum())}
    entry["failure_rate"] = (n - ok.sum()) / n
    entry["failure_rate_ci"] = stats.wilson(int(n - ok.sum()), n)
    for m in METRICS:
        x = runs[f"{kind}.{m}"][ok]
        d = stats.describe(x)
        entry[m] = {k: d[k] for k in ("mean", "mean_ci", "median", "p95", "p95_ci")}
    ageing = (summary.get("ageing") or {}).get("compensators", {}).get(kind)
    entry["ageing_slope"] = None if ageing is None else ageing["slope_m_per_unit_scale"]
    entry["ageing_slope_ci"] = None if ageing is None else ageing["slope_ci"]
    return entry, ok


def build(cfg: CompareConfig, directory: Path, results: dict[str, Any]) -> dict[str, Any]:
    """The leaderboard (plain data) from the comparison's Monte Carlo outputs."""
    board: dict[str, Any] = {"settings": cfg.to_dict(), "plants": {}}
    for plant in cfg.plants:
        rows = []
        for variant in ("default", "tuned"):
            runs = _runs(directory / plant / variant)
            summary = results[plant][variant]
            entries = {}
            oks = {}
            for kind in cfg.kinds:
                entries[kind], oks[kind] = _entry(runs, kind, summary)
            for kind in cfg.kinds:
                if variant == "tuned" and kind in REFERENCES:
                    continue  # nothing to tune: the default row is the same runs
                e = entries[kind]
                e["estimator"], e["gains"] = kind, ("-" if kind in REFERENCES else variant)
                if kind in cfg.estimators:
                    source = results[plant][
                        "tuned_gains" if variant == "tuned" else "default_gains"
                    ]
                    e["gain_values"] = source[kind]
                    if variant == "tuned":  # how its tuning stopped (converged or not)
                        e["tuning"] = results[plant]["tuning"][kind]
                if "nlga" in cfg.kinds and kind != "nlga":
                    both = oks[kind] & oks["nlga"]
                    e["vs_nlga"] = {}
                    for m in PAIRED:
                        d = runs[f"{kind}.{m}"][both] - runs[f"nlga.{m}"][both]
                        e["vs_nlga"][m] = {
                            "mean": float(d.mean()) if d.size else math.nan,
                            "ci": bootstrap_mean(d),
                            "runs": int(d.size),
                            "win_rate": float(np.mean(d < 0)) if d.size else math.nan,
                        }
                rows.append(e)
        rows.sort(key=lambda e: e["tracking_rmse"]["mean"] if e["failed"] < e["runs"] else math.inf)
        board["plants"][plant] = rows
    return board


NOT_CONVERGED = "not converged"
"""The mark of a tuned row whose tuning stopped without converging (the step budget, or
rejected steps): its gains are where the tuner was, not an optimum."""


def _not_converged(e: dict[str, Any]) -> bool:
    return bool(e.get("tuning")) and not e["tuning"]["converged"]


def _stopped_note(board: dict[str, Any]) -> str | None:
    """The sentence under a table that has non-converged tunings (``None`` if none has)."""
    rows = [e for rows in board["plants"].values() for e in rows if _not_converged(e)]
    if not rows:
        return None
    budget = board["settings"]["tune_steps"]
    at_budget = sum(e["tuning"]["steps_taken"] >= e["tuning"]["steps"] for e in rows)
    why = (
        f"stopped at the {budget}-step budget"
        if at_budget == len(rows)
        else "stopped at the step budget or on rejected steps (tuned.json says which)"
    )
    return (
        f"{NOT_CONVERGED}: the tuning {why} without converging; its gains are where the "
        "optimiser was then, not an optimum (more `--tune-steps` may move them)."
    )


def _fmt(x, digits=4) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "—"
    return f"{x:.{digits}g}"


def markdown(board: dict[str, Any], units: dict[str, tuple[str, str]]) -> str:
    """The leaderboard as Markdown: one table per plant, best tracking first."""
    out = ["# Which friction estimator? — `jaxftc compare` leaderboard", ""]
    s = board["settings"]
    out.append(
        f"Every estimator tuned with the same Adam budget ({s['tune_steps']} steps, "
        f"{s['batch']} training runs, objective: "
        + " + ".join(f"{w:g} x {t}" for t, w in s["objective"].items())
        + " mean square), then all "
        f"evaluated on the same {s['runs']} held-out Monte Carlo runs (common random numbers). "
        "Mean over runs with 95 % interval; p95 = 95th percentile over runs; Δ vs nlga = paired "
        "mean difference with the same gains (negative: better than nlga), BCa bootstrap 95 %."
    )
    rec = board.get("record")
    if rec:
        m = rec["machine"]
        out.append("")
        out.append(
            f"Produced by `{rec['command']}` on "
            f"{m['cpu']} ({m['logical_cores']} logical cores, {m['jax_backend']}), "
            f"{rec['created']}, in {rec['wall_s'] / 60:.1f} min; jax {rec['versions']['jax']}."
        )
    out.append("")
    out += summary_table(board, units)
    out.append("")
    for plant, rows in board["plants"].items():
        y, f = units[plant]
        out.append(f"## {plant}")
        out.append("")
        out.append(
            f"| estimator | gains | tracking RMSE ({y}) | p95 | Δ vs nlga | estimate RMSE ({f}) "
            f"| RMS u ({f}) | TV u ({f}) | failures | ageing slope ({y}/scale) |"
        )
        out.append("|---|---|---|---|---|---|---|---|---|---|")
        for e in rows:
            t = e["tracking_rmse"]
            lo, hi = t["mean_ci"]
            vs = e.get("vs_nlga", {}).get("tracking_rmse")
            vs_txt = (
                "—"
                if vs is None
                else f"{_fmt(vs['mean'], 3)} [{_fmt(vs['ci'][0], 2)}, {_fmt(vs['ci'][1], 2)}]"
            )
            fl, fh = e["failure_rate_ci"]
            mean = f"{_fmt(t['mean'])} [{_fmt(lo, 3)}, {_fmt(hi, 3)}]"
            gains = e["gains"] + (f" ({NOT_CONVERGED})" if _not_converged(e) else "")
            out.append(
                f"| {e['estimator']} | {gains} | {mean} "
                f"| {_fmt(t['p95'])} | {vs_txt} | {_fmt(e['compensator_estimate_rmse']['mean'])} "
                f"| {_fmt(e['control_effort']['mean'])} | {_fmt(e['control_variation']['mean'])} "
                f"| {e['failed']}/{e['runs']} [{100 * fl:.1f}, {100 * fh:.1f}] % "
                f"| {_fmt(e['ageing_slope'], 3)} |"
            )
        out.append("")
        note = _stopped_note({**board, "plants": {plant: rows}})
        if note:
            out.append(note)
            out.append("")
        gains = [e for e in rows if e.get("gain_values")]
        if gains:
            out.append(
                "Gains: "
                + "; ".join(
                    f"{e['estimator']} ({e['gains']}) "
                    + ", ".join(
                        f"{k.split('.', 1)[1]} {_fmt(v)}" for k, v in e["gain_values"].items()
                    )
                    for e in gains
                )
            )
            out.append("")
    return "\n".join(out)


def summary_table(board: dict[str, Any], units: dict[str, tuple[str, str]]) -> list[str]:
    """One row per estimator, per plant its mean tracking RMSE at its defaults and tuned, and
    the tuned one against nlga tuned (paired mean difference, in % of nlga's mean)."""
    plants_ = list(board["plants"])
    head = "| estimator | " + " | ".join(
        f"{p}: tracking RMSE ({units[p][0]}), default → tuned | vs nlga tuned" for p in plants_
    )
    lines = [
        "## Summary",
        "",
        head + " |",
        "|---|" + "---|---|" * len(plants_),
    ]
    kinds = [*board["settings"]["estimators"], *REFERENCES]
    for kind in kinds:
        cells = [kind]
        for p in plants_:
            rows = {(e["estimator"], e["gains"]): e for e in board["plants"][p]}
            nlga = rows.get(("nlga", "tuned"))
            if kind in REFERENCES:
                e = rows[(kind, "-")]
                cells.append(f"{_fmt(e['tracking_rmse']['mean'])}")
                ref = rows.get(("nlga", "default"))
            else:
                d, t = rows[(kind, "default")], rows[(kind, "tuned")]
                cells.append(
                    f"{_fmt(d['tracking_rmse']['mean'])} → {_fmt(t['tracking_rmse']['mean'])}"
                    + (f" ({NOT_CONVERGED})" if _not_converged(t) else "")
                )
                e, ref = t, nlga
            vs = e.get("vs_nlga", {}).get("tracking_rmse")
            if vs is None or ref is None:
                cells.append("—")
            else:
                scale = 100.0 / ref["tracking_rmse"]["mean"]
                lo, hi = vs["ci"]
                cells.append(f"{vs['mean'] * scale:+.1f} % [{lo * scale:+.1f}, {hi * scale:+.1f}]")
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "vs nlga tuned: the paired mean difference of tracking RMSE on the same runs, in % of "
        "nlga's (tuned) mean, with its BCa bootstrap 95 % interval (none and oracle: against "
        "nlga at its defaults). Negative: better than nlga.",
    ]
    note = _stopped_note(board)
    if note:
        lines += ["", note]
    return lines


def write(directory: Path, board: dict[str, Any]) -> None:
    """``leaderboard.json``, ``leaderboard.csv`` and ``leaderboard.md``."""
    from jaxftc import plants

    write_json(directory / "leaderboard.json", board)
    buf = io.StringIO()
    w = csv.writer(buf)
    header = [
        "plant",
        "estimator",
        "gains",
        "runs",
        "failed",
        "failure_rate",
        "failure_rate_lo",
        "failure_rate_hi",
    ]
    for m in METRICS:
        header += [f"{m}_mean", f"{m}_lo", f"{m}_hi", f"{m}_p95"]
    header += ["ageing_slope", "ageing_slope_lo", "ageing_slope_hi"]
    for m in PAIRED:
        header += [f"{m}_minus_nlga", f"{m}_minus_nlga_lo", f"{m}_minus_nlga_hi"]
    # Tuned rows: whether the tuning converged, its steps and why it stopped (others empty).
    header += ["tuning_converged", "tuning_steps_taken", "tuning_stopped_because"]
    w.writerow(header)
    for plant, rows in board["plants"].items():
        for e in rows:
            row = [
                plant,
                e["estimator"],
                e["gains"],
                e["runs"],
                e["failed"],
                e["failure_rate"],
                *e["failure_rate_ci"],
            ]
            for m in METRICS:
                row += [e[m]["mean"], *e[m]["mean_ci"], e[m]["p95"]]
            ci = e["ageing_slope_ci"] or (None, None)
            row += [e["ageing_slope"], *ci]
            for m in PAIRED:
                v = e.get("vs_nlga", {}).get(m)
                row += ["", "", ""] if v is None else [v["mean"], *v["ci"]]
            t = e.get("tuning")
            row += [None] * 3 if not t else [t["converged"], t["steps_taken"], t["reason"]]
            w.writerow(["" if x is None else x for x in row])
    atomic_write_bytes(directory / "leaderboard.csv", buf.getvalue().encode())
    units = {}
    for plant in board["plants"]:
        p = plants.get(plant)
        units[plant] = (p.output_unit, p.input_unit)
    atomic_write_bytes(directory / "leaderboard.md", markdown(board, units).encode())


def plots(cfg: CompareConfig, directory: Path, board: dict[str, Any], scenarios) -> list[str]:
    """``ecdf_tracking_rmse.png``, ``tuned_gains.png`` and ``<plant>/estimates.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from montecarlo.report import COLORS

    written = []

    def save(fig, path):
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
        plt.close(fig)
        atomic_write_bytes(path, buf.getvalue())
        written.append(str(path.relative_to(directory)))

    save(ecdf_figure(cfg, directory), directory / "ecdf_tracking_rmse.png")
    save(gains_figure(cfg, board), directory / "tuned_gains.png")
    for plant in cfg.plants:
        fig = _estimates_figure(plt, cfg, directory / plant, COLORS)
        save(fig, directory / plant / "estimates.png")
    return written


def ecdf_figure(cfg: CompareConfig, directory: Path):
    """The empirical distribution of the tracking RMSE over the held-out runs, per plant (one
    panel each) and estimator, tuned (solid) and at the defaults (dashed), on a logarithmic
    axis with labelled ticks. Returns the figure (``matplotlib.figure.Figure``)."""
    import matplotlib.pyplot as plt

    from jaxftc import plants
    from montecarlo.report import COLORS

    n = len(cfg.plants)
    fig, axes = plt.subplots(1, n, figsize=(5 * n, 4), squeeze=False)
    for ax, plant in zip(axes[0], cfg.plants, strict=True):
        seen = []
        for variant, style in (("default", "--"), ("tuned", "-")):
            runs = _runs(directory / plant / variant)
            for kind in cfg.kinds:
                if variant == "tuned" and kind in REFERENCES:
                    continue
                ok = runs[f"{kind}.status"] == "ok"
                x = np.sort(runs[f"{kind}.tracking_rmse"][ok])
                if x.size:
                    seen.append(x[x > 0])  # the tick range: what a log axis shows
                    label = kind if (variant == "tuned" or kind in REFERENCES) else None
                    ax.step(
                        x,
                        np.arange(1, x.size + 1) / x.size,
                        style,
                        where="post",
                        color=COLORS.get(kind),
                        label=label,
                        lw=1.2,
                    )
        values = np.concatenate(seen) if seen else np.zeros(0)
        if values.size:
            log_ticks(ax, float(values.min()), float(values.max()))
        ax.set_xlabel(f"tracking RMSE ({plants.get(plant).output_unit})")
        ax.set_ylabel("fraction of runs")
        ax.set_title(f"{plant} (solid tuned, dashed default)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    return fig


def log_ticks(ax, low: float, high: float) -> None:
    """The x axis of ``ax`` logarithmic over data in ``[low, high]`` (positive), with at least
    three labelled ticks: the decades where the data span several, else 1, 2 and 5 or every
    integer times a decade, and evenly spaced values where even those are too few (a span
    under a factor of about 1.5)."""
    import matplotlib.ticker as ticker

    every = tuple(float(k) for k in range(1, 10))
    ax.set_xscale("log")
    for subs in ((1.0,), (1.0, 2.0, 5.0), every):
        locator = ticker.LogLocator(subs=subs, numticks=12)
        ticks = locator.tick_values(low, high)
        if np.count_nonzero((ticks >= low) & (ticks <= high)) >= 3:
            break
    else:
        locator = ticker.MaxNLocator(5)
    ax.xaxis.set_major_locator(locator)
    # Every tick the locator gives is labelled (the default labels only decades).
    ax.xaxis.set_major_formatter(
        ticker.LogFormatterSciNotation(labelOnlyBase=False, minor_thresholds=(np.inf, np.inf))
    )
    ax.xaxis.set_minor_locator(ticker.LogLocator(subs=every, numticks=12))
    ax.xaxis.set_minor_formatter(ticker.NullFormatter())


def gains_figure(cfg: CompareConfig, board: dict[str, Any]):
    """Each tuned gain against its default, ``log10(tuned / default)``, per plant (one panel
    each), within the tuning's box (dotted); the bars of a tuning that did not converge are
    hatched (its gains are where the optimiser stopped, not an optimum). Returns the figure."""
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    from montecarlo.report import COLORS

    n = len(cfg.plants)
    fig, axes = plt.subplots(1, n, figsize=(5 * n, 4), squeeze=False)
    any_stopped = False
    for ax, plant in zip(axes[0], cfg.plants, strict=True):
        labels, ratios, colors, hatches = [], [], [], []
        for e in board["plants"][plant]:
            if e["gains"] != "tuned":
                continue
            default = next(
                r
                for r in board["plants"][plant]
                if r["estimator"] == e["estimator"] and r["gains"] == "default"
            )["gain_values"]
            stopped = _not_converged(e)
            any_stopped |= stopped
            for k, v in e["gain_values"].items():
                labels.append(k)
                ratios.append(v / default[k])
                colors.append(COLORS.get(e["estimator"]))
                hatches.append("//" if stopped else None)
        bars = ax.barh(range(len(labels)), np.log10(ratios), color=colors)
        for bar, hatch in zip(bars, hatches, strict=True):
            if hatch:
                bar.set_hatch(hatch)
                bar.set_edgecolor("0.2")
        ax.set_yticks(range(len(labels)), labels, fontsize=7)
        ax.axvline(0, color="k", lw=0.8)
        lim = math.log10(cfg.bound_factor)
        for edge in (-lim, lim):
            ax.axvline(edge, color="0.5", ls=":", lw=0.8)
        ax.set_xlabel("log10(tuned / default)  (dotted: the box)")
        ax.set_title(plant)
    fig.tight_layout()
    if any_stopped:  # under the panels (a saved figure's tight box takes it in)
        note = Patch(
            facecolor="white",
            edgecolor="0.2",
            hatch="//",
            label=f"hatched: tuning {NOT_CONVERGED} (the gains where the optimiser stopped)",
        )
        fig.legend(handles=[note], loc="upper center", bbox_to_anchor=(0.5, 0.0), fontsize=8)
    return fig


def _estimates_figure(plt, cfg: CompareConfig, pdir: Path, colors):
    """Every estimator's applied estimate against the true friction on held-out run 0 (its
    drawn scenario and noise), tuned gains, over the last 4 s."""
    import jax

    from jaxftc.compensators import selectors
    from jaxftc.distribution import sample
    from jaxftc.rollout import build, rollout
    from montecarlo.config import from_toml_file
    from montecarlo.engine import run_keys

    mc = from_toml_file(pdir / "tuned" / "config.toml")
    loop = build(mc.scenario).with_estimators(cfg.kinds)
    k_sample, k_noise = run_keys(jax.random.key(mc.seed), 0)
    drawn, _ = sample(mc.distribution, loop, k_sample)
    hots = selectors(cfg.kinds, loop.params.sample_time.dtype)

    @jax.jit
    def record(hot):
        traj, _ = rollout(drawn.replace(compensator=hot), k_noise)
        return traj.time, traj.friction, traj.estimate

    time_, friction, estimate = jax.vmap(record)(hots)
    t = np.asarray(time_[0])
    keep = t >= t[-1] - 4.0
    fig, ax = plt.subplots(figsize=(8, 4.5))
    j_nlga = cfg.kinds.index("nlga") if "nlga" in cfg.kinds else 0
    for j, kind in enumerate(cfg.kinds):
        if kind in REFERENCES:
            continue
        ax.plot(t[keep], np.asarray(estimate[j])[keep], color=colors.get(kind), lw=0.9, label=kind)
    ax.plot(
        t[keep],
        np.asarray(friction[j_nlga])[keep],
        color="k",
        lw=1.4,
        zorder=10,
        label="true friction (nlga's run)",
    )
    plant = mc.scenario.plant_model
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"friction force ({plant.input_unit})")
    ax.set_title(f"{plant.name}: estimates on held-out run 0 (tuned gains, each in its own loop)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    return fig
