"""From per-run results to ``runs.csv``, ``summary.json`` and the plots.

Friction-estimate RMSE "of a compensator" is the RMSE of the estimate that compensator
applies: the NLGA filter's under ``nlga``, the model-based estimate under ``model``, a rival
estimator's under its name. Under ``none`` and ``oracle`` nothing estimated is applied; the
NLGA filter still runs in those loops and its RMSE is reported (``runs.csv`` has the NLGA,
model-based and applied estimates' RMSE for every compensator).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from jaxftc import estimators
from jaxftc.cli.provenance import atomic_write_bytes
from jaxftc.distribution import friction_scale

from . import stats
from .config import MonteCarloConfig
from .engine import METRICS, STATUSES, ChunkResult

OK, DIVERGED, NONFINITE = (STATUSES.index(s) for s in ("ok", "diverged", "nonfinite"))

SUMMARY_METRICS = ("tracking_rmse", "friction_estimate_rmse", "max_abs_excursion", "control_effort")


COLORS = estimators.COLORS


def factor_label(name: str, relative: bool) -> str:
    """What a drawn value of distribution parameter ``name`` is relative to (the reference
    values of :mod:`jaxftc.distribution`): the nominal model's value for ``plant.*`` and
    ``nominal.*``, a common factor for ``friction_scale``, else the scenario's own value."""
    if not relative:
        return "value"
    if name.startswith(("plant.", "nominal.")):
        return "x nominal"
    if name == "friction_scale":
        return "factor"
    return "x scenario value"


def applied_estimate_rmse(result: ChunkResult, kinds) -> np.ndarray:
    """(n, k) RMSE of the friction estimate each compensator of ``kinds`` (the columns)
    applies (see module docstring)."""
    out = result.metrics["friction_estimate_rmse"].copy()
    for j, kind in enumerate(kinds):
        if kind not in ("none", "oracle", "nlga"):
            out[:, j] = result.metrics["compensator_estimate_rmse"][:, j]
    return out


def _metric(result: ChunkResult, name: str, kinds) -> np.ndarray:
    if name == "friction_estimate_rmse":
        return applied_estimate_rmse(result, kinds)
    return result.metrics[name]


def write_csv(path: Path, result: ChunkResult, kinds) -> None:
    """One row per run: index, sampled values, per compensator every metric and the status
    (floats as ``repr``: the shortest text that reads back to the same double)."""
    buf = io.StringIO()
    w = csv.writer(buf)
    draws = list(result.draws)
    header = ["index"] + draws
    columns: list[list] = [result.index.astype(np.int64).tolist()]
    columns += [np.asarray(result.draws[d], np.float64).tolist() for d in draws]
    names = np.array(STATUSES)
    for j, c in enumerate(kinds):
        header += [f"{c}.{m}" for m in METRICS] + [f"{c}.status"]
        columns += [np.asarray(result.metrics[m][:, j], np.float64).tolist() for m in METRICS]
        columns.append(names[result.status[:, j].astype(np.int64)].tolist())
    w.writerow(header)
    w.writerows(zip(*columns, strict=True))  # csv writes a float as its repr
    atomic_write_bytes(path, buf.getvalue().encode())


def read_csv(path: Path) -> dict[str, np.ndarray]:
    """``runs.csv`` back as columns (floats, statuses as strings)."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    cols = {}
    for j, name in enumerate(header):
        values = [r[j] for r in body]
        cols[name] = np.array(values) if name.endswith(".status") else np.array(values, float)
    return cols


def ageing_scale(cfg: MonteCarloConfig, result: ChunkResult) -> np.ndarray | None:
    """Per-run friction ageing factor (geometric mean of the Fc, Fs, Fv factors), or None."""
    try:
        scale = np.asarray(friction_scale(cfg.distribution, result.draws), np.float64)
    except Exception:  # absolute friction entries: no factor
        return None
    scale = np.broadcast_to(scale, result.index.shape)
    return scale if np.ptp(scale) > 0 else None


def ageing(cfg: MonteCarloConfig, result: ChunkResult, bins: int = 6) -> dict[str, Any] | None:
    """Tracking RMSE against the friction ageing factor, per compensator.

    Per compensator: a least-squares slope (m per unit of scale) with its interval, the median
    tracking RMSE in equal-width bins of the scale, and the ratio of the last bin's median to
    the first's (1 = flat).
    """
    scale = ageing_scale(cfg, result)
    if scale is None:
        return None
    edges = np.linspace(scale.min(), scale.max(), bins + 1)
    which = np.clip(np.digitize(scale, edges[1:-1]), 0, bins - 1)
    out: dict[str, Any] = {
        "scale": "geometric mean of the plant's Fc, Fs, Fv factors (x friction_scale)",
        "bin_edges": edges.tolist(),
        "compensators": {},
    }
    for j, c in enumerate(cfg.compensators):
        ok = result.status[:, j] == OK
        y = result.metrics["tracking_rmse"][:, j]
        med = [
            float(np.median(y[ok & (which == b)])) if np.any(ok & (which == b)) else math.nan
            for b in range(bins)
        ]
        fit = stats.linear_fit(scale[ok], y[ok])
        out["compensators"][c] = {
            "slope_m_per_unit_scale": fit["slope"],
            "slope_ci": fit["slope_ci"],
            "median_per_bin": med,
            "last_over_first_bin": med[-1] / med[0] if med[0] else math.nan,
        }
    return out


def summary(cfg: MonteCarloConfig, result: ChunkResult) -> dict[str, Any]:
    """The ``summary.json`` content."""
    n = result.index.size
    per: dict[str, Any] = {}
    kinds = cfg.compensators
    for j, c in enumerate(kinds):
        ok = result.status[:, j] == OK
        failed = int(n - ok.sum())
        entry: dict[str, Any] = {
            "runs": n,
            "ok": int(ok.sum()),
            "diverged": int(np.sum(result.status[:, j] == DIVERGED)),
            "nonfinite": int(np.sum(result.status[:, j] == NONFINITE)),
            "failure_rate": failed / n,
            "failure_rate_ci": stats.wilson(failed, n),
        }
        per[c] = entry
    values = {m: _metric(result, m, kinds) for m in SUMMARY_METRICS}
    cells = [(c, m) for c in kinds for m in SUMMARY_METRICS]
    ok = {c: result.status[:, kinds.index(c)] == OK for c in kinds}
    described = stats.describe_many([values[m][ok[c], kinds.index(c)] for c, m in cells])
    for (c, m), d in zip(cells, described, strict=True):
        per[c][m] = d
    pairs: dict[str, Any] = {}
    others = [k for k in kinds if k not in ("nlga", "oracle")] if "nlga" in kinds else []
    cells = [(o, m) for o in others for m in SUMMARY_METRICS]
    a = kinds.index("nlga") if others else 0
    both = {o: ok["nlga"] & ok[o] for o in others}
    differences = stats.paired_many(
        [(values[m][both[o], a], values[m][both[o], kinds.index(o)]) for o, m in cells]
    )
    for (o, m), d in zip(cells, differences, strict=True):
        pairs.setdefault(f"nlga-{o}", {})[m] = d
    return {
        "runs": n,
        "compensators": per,
        "paired_differences": pairs,
        "ageing": ageing(cfg, result),
        "notes": {
            "intervals": "95 %: mean normal, quantiles order statistics, std bootstrap, "
            "proportions Wilson",
            "friction_estimate_rmse": "of the estimate each compensator applies; none and "
            "oracle report the NLGA filter running in their loop",
            "paired": "a - b over runs where both are ok; win_rate = P(a < b)",
            "window_s": list(cfg.scenario.window),
        },
    }


ECDF_POINTS = 2000
"""An ECDF is drawn through at most this many of its corners (evenly spaced in rank, the
first and last included): a figure 660 pixels wide shows no more, and drawing 10,000 steps per
curve was most of the plots' time."""
SCATTER_RUNS = 2000
"""The sensitivity panels scatter the first this many runs; their median line and 25-75 %
band are over every run."""


def ecdf_points(n: int, most: int = ECDF_POINTS) -> np.ndarray:
    """Ranks (0-based) of the ECDF corners drawn out of ``n``: all, or ``most`` evenly spaced."""
    if n <= most:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0, n - 1, most)).astype(np.int64))


def binned_quantiles(x: np.ndarray, y: np.ndarray, bins: int = 10):
    """``(centre, q)``: the 25/50/75 % quantiles of ``y`` in ``bins`` equal-count bins of
    ``x`` (``q`` shape ``(bins, 3)``), at each bin's median ``x``."""
    order = np.argsort(x, kind="stable")
    parts = [p for p in np.array_split(order, min(bins, max(x.size, 1))) if p.size]
    centre = np.array([np.median(x[p]) for p in parts])
    q = np.array([np.quantile(y[p], [0.25, 0.5, 0.75]) for p in parts]).reshape(-1, 3)
    return centre, q


FIGURES = (
    "ecdf_tracking_rmse",
    "ecdf_friction_estimate_rmse",
    "sensitivity",
    "ageing",
    "friction_error_envelope",
)
"""The Monte Carlo's figures, in the order :func:`plots` draws them (each one ``NAME.png``,
where its data is there: the sensitivity panels need sampled parameters and the NLGA and
model compensators, the ageing plot a friction-ageing draw, the envelope recorded runs)."""


def plots(
    directory: Path,
    cfg: MonteCarloConfig,
    result: ChunkResult,
    env=None,
    take: Callable[[str], bool] | None = None,
    reverse: bool = False,
) -> dict[str, str | None]:
    """Write the PNG plots.

    Args:
        take: draws figure ``name`` (of :data:`FIGURES`) only where ``take(name)`` is true,
            asked just before it is drawn (processes sharing the figures claim them one by
            one); default: every figure.
        reverse: go through the figures from the last one (the second of two processes
            sharing them).

    Returns:
        ``{figure: file name, or None where it has nothing to show}`` for the figures drawn
        here, in :data:`FIGURES` order.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory = Path(directory)
    colors = COLORS
    kinds = cfg.compensators

    def save(fig, name):
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
        plt.close(fig)
        atomic_write_bytes(directory / name, buf.getvalue())
        return name

    plant = cfg.scenario.plant_model
    y_unit, f_unit = plant.output_unit, plant.input_unit

    def ecdf(metric, label):
        fig, ax = plt.subplots(figsize=(6, 4))
        values = _metric(result, metric, kinds)
        for j, c in enumerate(kinds):
            x = np.sort(values[result.status[:, j] == OK, j])
            if x.size:
                keep = ecdf_points(x.size)
                ax.step(x[keep], (keep + 1) / x.size, where="post", color=colors[c], label=c)
        ax.set_xlabel(label)
        ax.set_ylabel("fraction of runs")
        ax.set_title(f"{plant.title}: ECDF over {result.index.size} runs")
        ax.grid(alpha=0.3)
        ax.legend()
        return save(fig, f"ecdf_{metric}.png")

    def sensitivity():
        names = [n for n in result.draws if np.ptp(result.draws[n]) > 0]
        if not (names and "nlga" in kinds and "model" in kinds):
            return None
        a, b = kinds.index("nlga"), kinds.index("model")
        both = (result.status[:, a] == OK) & (result.status[:, b] == OK)
        diff = result.metrics["tracking_rmse"][:, a] - result.metrics["tracking_rmse"][:, b]
        cols = 3
        rows = -(-len(names) // cols)
        fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3 * rows), squeeze=False)
        for ax, name in zip(axes.flat, names, strict=False):
            x, y = result.draws[name][both], diff[both]
            shown = slice(0, SCATTER_RUNS)
            ax.scatter(x[shown], y[shown], s=3, alpha=0.4, lw=0)
            centre, q = binned_quantiles(x, y)
            ax.plot(centre, q[:, 1], "k-", lw=1.2)
            ax.fill_between(centre, q[:, 0], q[:, 2], color="k", alpha=0.15, lw=0)
            ax.axhline(0, color="k", lw=0.8)
            ax.set_xlabel(f"{name} ({factor_label(name, cfg.distribution[name].relative)})")
            ax.set_ylabel(f"nlga - model tracking RMSE ({y_unit})")
        for ax in list(axes.flat)[len(names) :]:
            ax.axis("off")
        fig.suptitle(
            "Sensitivity: paired difference against each sampled parameter "
            f"(points: first {min(SCATTER_RUNS, int(both.sum()))} runs; line, band: median, "
            "25-75 % in 10 equal-count bins of all)"
        )
        fig.tight_layout()
        return save(fig, "sensitivity.png")

    def ageing():
        scale = ageing_scale(cfg, result)
        if scale is None:
            return None
        fig, ax = plt.subplots(figsize=(6, 4))
        edges = np.linspace(scale.min(), scale.max(), 9)
        mids = 0.5 * (edges[1:] + edges[:-1])
        which = np.clip(np.digitize(scale, edges[1:-1]), 0, 7)
        for j, c in enumerate(kinds):
            ok = result.status[:, j] == OK
            y = result.metrics["tracking_rmse"][:, j]
            q = np.array(
                [
                    np.quantile(y[ok & (which == k)], [0.25, 0.5, 0.75])
                    if np.any(ok & (which == k))
                    else [np.nan] * 3
                    for k in range(8)
                ]
            )
            ax.plot(mids, q[:, 1], "o-", color=colors[c], label=c)
            ax.fill_between(mids, q[:, 0], q[:, 2], color=colors[c], alpha=0.15)
        ax.set_xlabel("friction ageing factor (geometric mean of Fc, Fs, Fv factors)")
        ax.set_ylabel(f"tracking RMSE ({y_unit}): median, 25-75 %")
        ax.set_title("Friction ageing: the model-based compensator keeps nominal Fc, Fv")
        ax.grid(alpha=0.3)
        ax.legend()
        return save(fig, "ageing.png")

    def envelope():
        if env is None:
            return None
        time, error, ok = env
        fig, ax = plt.subplots(figsize=(7, 4))
        for c, err in error.items():
            e = err[ok[c]]
            if e.shape[0]:
                lo, med, hi = np.quantile(e, [0.05, 0.5, 0.95], axis=0)
                ax.plot(time, med, color=colors[c], label=f"{c}: median")
                ax.fill_between(time, lo, hi, color=colors[c], alpha=0.2, label=f"{c}: 5-95 %")
        ax.set_xlabel("time (s)")
        ax.set_ylabel(f"friction estimate - true friction ({f_unit})")
        runs = next(iter(error.values())).shape[0]
        ax.set_title(f"Friction-estimate error over time ({runs} runs)")
        ax.grid(alpha=0.3)
        ax.legend()
        return save(fig, "friction_error_envelope.png")

    draw = {
        "ecdf_tracking_rmse": lambda: ecdf("tracking_rmse", f"tracking RMSE ({y_unit})"),
        "ecdf_friction_estimate_rmse": lambda: ecdf(
            "friction_estimate_rmse", f"friction-estimate RMSE ({f_unit})"
        ),
        "sensitivity": sensitivity,
        "ageing": ageing,
        "friction_error_envelope": envelope,
    }
    done = {}
    for name in reversed(FIGURES) if reverse else FIGURES:
        if take is None or take(name):
            done[name] = draw[name]()
    return {name: done[name] for name in FIGURES if name in done}


def written(figures: dict[str, str | None]) -> list[str]:
    """The file names :func:`plots` wrote, in :data:`FIGURES` order."""
    return [figures[n] for n in FIGURES if figures.get(n)]
