"""PNG figures of a tuning run: the loss curve and the (beta, lambda) landscape with the path.

Drawn on :class:`matplotlib.figure.Figure` directly (no pyplot state, no backend switch).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from .grid import Grid
from .optimize import Result
from .parameters import ParameterSet


def _log_edges(centres: np.ndarray) -> np.ndarray:
    """Cell edges of log-spaced centres: geometric midpoints, extended half a cell at the ends."""
    z = np.log(centres)
    mid = 0.5 * (z[1:] + z[:-1])
    return np.exp(np.concatenate([[z[0] - (mid[0] - z[0])], mid, [z[-1] + (z[-1] - mid[-1])]]))


def _axis_label(parameters: ParameterSet, i: int) -> str:
    p = parameters.parameters[i]
    return p.name if p.label == p.name else f"{p.label} ({p.name})"


def loss_curve(result: Result, path: str | Path, heldout: dict | None = None) -> None:
    """Objective and gradient norm per step (log scales).

    Args:
        result: from :func:`tuning.optimize.minimize`.
        path: PNG file.
        heldout: optional ``{"baseline": J, "tuned": J}`` on the held-out batch (exact
            friction), drawn as horizontal lines for scale.
    """
    steps = np.array([s.step for s in result.history])
    loss = np.array([s.loss for s in result.history])
    ok = np.array([s.accepted for s in result.history])
    gnorm = np.array([s.grad_norm for s in result.history])
    fig = Figure(figsize=(7, 6))
    a, b = fig.subplots(2, 1, sharex=True)
    a.semilogy(steps[ok], loss[ok], ".-", label="training objective (smooth friction)")
    if (~ok).any():
        a.plot(steps[~ok], np.full((~ok).sum(), np.nanmin(loss[ok])), "rx", label="rejected step")
    if heldout:
        a.axhline(heldout["baseline"], color="gray", ls="--", label="held-out, initial (exact)")
        a.axhline(heldout["tuned"], color="k", ls=":", label="held-out, tuned (exact)")
    a.set_ylabel("objective J")
    a.legend(fontsize=8)
    a.grid(True, which="both", alpha=0.3)
    b.semilogy(steps[ok], gnorm[ok], ".-", color="C1")
    b.set_ylabel("|dJ/dlog(theta)| / J0")
    b.set_xlabel("optimiser step")
    b.grid(True, which="both", alpha=0.3)
    fig.suptitle(f"tuning: {result.reason}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def landscape(
    grid: Grid,
    parameters: ParameterSet,
    result: Result,
    path: str | Path,
    baseline: np.ndarray,
) -> None:
    """Heatmap of ``log10 J`` over the first two parameters, with the optimisation path.

    A one-parameter grid is drawn as a curve with the path's points on it.
    """
    path_z = np.array([s.log_values for s in result.history if s.accepted])
    path_v = np.exp(path_z)
    tuned = np.exp(result.log_values)
    fig = Figure(figsize=(7, 5.5))
    ax = fig.subplots()
    if len(grid.axes) == 2:
        x, y = grid.axes
        mesh = ax.pcolormesh(
            _log_edges(x), _log_edges(y), np.log10(grid.loss).T, shading="flat", cmap="viridis"
        )
        fig.colorbar(mesh, ax=ax, label="log10 J (training batch, smooth friction)")
        ax.plot(path_v[:, 0], path_v[:, 1], "w.-", lw=1, ms=3, label="optimisation path")
        ax.plot(*baseline[:2], "o", mfc="none", mec="r", ms=10, mew=2, label="initial")
        ax.plot(*tuned[:2], "*", color="r", ms=14, label="tuned")
        ax.plot(*grid.best_values[:2], "s", mfc="none", mec="w", ms=10, label="grid best")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(_axis_label(parameters, 0))
        ax.set_ylabel(_axis_label(parameters, 1))
        note = ""
        if len(parameters) > 2:
            note = " (other parameters at their tuned values)"
        ax.set_title("objective landscape" + note, fontsize=10)
    else:
        (x,) = grid.axes
        ax.loglog(x, grid.loss, "o-", label="grid")
        ax.loglog(
            path_v[:, 0],
            [s.loss for s in result.history if s.accepted],
            "r.-",
            label="optimisation path",
        )
        ax.axvline(baseline[0], color="gray", ls="--", label="initial")
        ax.set_xlabel(_axis_label(parameters, 0))
        ax.set_ylabel("J (training batch, smooth friction)")
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
